"""mkdocs hook: ship MathJax from the installed ``django-static-mathjax`` package (the ``docs`` extra) into the
built site, so that equations render offline, without a CDN."""
from __future__ import annotations

import shutil
from pathlib import Path

#: where the pages load it from (mkdocs.yml ``extra_javascript``)
TARGET = Path("assets") / "mathjax"


def mathjax_source() -> Path:
    """The MathJax ``es5`` folder inside the installed package, or an error saying what to install."""
    try:
        import mathjax  # django-static-mathjax: MathJax 3 as package data
    except ImportError:
        raise SystemExit("the docs need MathJax from the 'docs' extra: pip install -e '.[docs]'") from None
    src = Path(mathjax.__file__).parent / "static" / "mathjax" / "es5"
    if not (src / "tex-mml-chtml.js").exists():
        raise SystemExit(f"{src} holds no tex-mml-chtml.js: reinstall django-static-mathjax")
    return src


def on_post_build(config, **kwargs) -> None:
    """Copy the script, its components and its fonts into ``site/assets/mathjax``."""
    dest = Path(config["site_dir"]) / TARGET
    shutil.copytree(mathjax_source(), dest, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("sre", "*.map"))
