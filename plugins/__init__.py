"""The built-in hocbf plugins, registered through entry points only."""
