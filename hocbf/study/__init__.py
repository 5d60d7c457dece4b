"""Uncertainty studies: study files, samplers, methods, the runner, results and figures."""
from __future__ import annotations

from .config import Cell, StudyConfig, load_study, parse_study
from .methods import METHODS, Method
from .results import format_table, read_results, reproducible
from .runner import Study, run_cell
from .sampler import BoxSampler, ListSampler, make_sampler
from .schema import StudyFile, json_schema

__all__ = ["BoxSampler", "Cell", "ListSampler", "METHODS", "Method", "Study", "StudyConfig", "StudyFile",
           "format_table", "json_schema", "load_study", "make_sampler", "parse_study", "read_results", "reproducible", "run_cell"]
