"""The ``hocbf`` command: ``run`` a study, list ``plugins``, ``plot`` a run's figures, ``render`` one of its
rollouts, ``fit`` a robot log, ``train-policy`` an RL nominal controller."""
from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from .errors import ConfigError, HocbfError

#: ``hocbf train-policy --steps``'s default: `hocbf.envs.train.DEFAULT_STEPS` (kept here, so that the help needs no
#: gymnasium import; a test holds the two equal)
TRAIN_STEPS = 100_000
#: ``hocbf train-policy --starts``'s choices: `hocbf.envs.env.STARTS` (a test holds the two equal)
TRAIN_STARTS = ("study", "workspace")
#: ``--workspace-margin``'s default: `hocbf.envs.env.WORKSPACE_MARGIN` (the same test)
WORKSPACE_MARGIN = 0.5
#: the help's description (plain text, no markup)
DESCRIPTION = ("Safety filters with learned high-order control barrier functions: run a study file, plot its "
               "figures, fit residuals to a robot log, list the plugins, or start a study for a new system.")


def _imports(args: argparse.Namespace, near: str | Path | None) -> list[str]:
    """``--import`` names resolved as every command does: ``NAME.py`` next to ``near`` (the study file; a run
    folder: in it, then beside it) first, then in the current folder, else a module name (`hocbf.study.imports`)."""
    from .study.imports import resolve_imports

    if near is None:
        return resolve_imports(args.imports, [None])
    near = Path(near)
    return resolve_imports(args.imports, [near, near.parent, None] if near.is_dir() else [near.parent, None])


def _import_now(args: argparse.Namespace, near: str | Path | None) -> None:
    """Import the ``--import`` modules now (commands that build plugins themselves: fit, train-policy, ...)."""
    from .study.config import import_modules

    import_modules(_imports(args, near), None, f"hocbf {args.command}", "--import")


def _run(args: argparse.Namespace) -> int:
    from .study import Study, format_table, load_study
    from .study.executors import make_executor, with_flags

    imports = _imports(args, args.study)
    study = Study(load_study(args.study, quick=args.quick, imports=imports))  # worker processes re-import
    study.check()
    spec = with_flags(study.config.executor, args.executor, workers=args.workers, address=args.address,
                      cpus_per_task=args.ray_cpus_per_task, gpus_per_task=args.ray_gpus_per_task)
    executor = make_executor(spec)
    out = args.out if args.out is not None else study.default_out()
    try:
        table = study.run(out, resume=args.resume, progress=not args.no_progress, executor=executor,
                          overwrite=args.overwrite, force=args.force)
    except KeyboardInterrupt:
        from .study.progress import say

        say(f"hocbf run: interrupted; the finished cells are in {out}: add --resume to continue")
        return 130
    print(f"{study.config.name}: {len(study.cells)} cell(s) x {len(study.config.evaluation.methods)} method(s) "
          f"-> {Path(out) / 'results.csv'}")
    print(format_table(table))
    if not args.no_plot and len(table):
        from .study.plots import plot_run

        written = plot_run(Path(out), formats=("png",))
        print(f"figures: {Path(out) / 'figures'} ({len(written)} PNG; PDF too: hocbf plot {out})")
    if "nonfinite" in table and table["nonfinite"].fillna(0).sum() > 0:
        print(f"hocbf run: the plant lost {int(table['nonfinite'].fillna(0).sum())} rollout(s) partway (NaN/inf): "
              f"see the nonfinite and note columns of {Path(out) / 'results.csv'}", file=sys.stderr)
    failed = list(dict.fromkeys(table.loc[table["status"] != "ok", "cell"])) if "status" in table else []
    if failed:
        print(f"hocbf run: {len(failed)} cell(s) failed ({', '.join(failed)}): see the error column of "
              f"{Path(out) / 'results.csv'}; --resume runs them again", file=sys.stderr)
        return 1
    return 0


def _plugins(args: argparse.Namespace) -> int:
    from .registry import GROUPS, plugins

    for group in GROUPS:
        found = plugins(group)
        print(f"{group}:")
        if not found:
            print("  (none)")
        width = max((len(n) for n in found), default=0)
        for name in sorted(found):
            print(f"  {name:<{width}}  {found[name].origin}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from .study.plots import plot_run

    imports = _imports(args, args.out)
    written = plot_run(Path(args.out), formats=tuple(args.format), imports=imports)
    if args.animate:
        from .study.animate import animate_run

        written += animate_run(Path(args.out), imports=imports)
    for path in written:
        print(path)
    return 0


def _render(args: argparse.Namespace) -> int:
    from .study.render import render_run
    from .study.render_gl import NoGLError

    try:
        path = render_run(Path(args.out), cell=args.cell, start=args.start, methods=args.method, fmt=args.format,
                          frames=args.frames, path=args.to,  # a string: a trailing / means a folder
                          imports=_imports(args, args.out))
    except NoGLError as exc:  # a headless machine without EGL/OSMesa: nothing to draw with, not a failure
        print(f"hocbf render: skipped: {exc}", file=sys.stderr)
        return 0
    print(path)
    return 0


def _fit(args: argparse.Namespace) -> int:
    from .learning import fit_log
    from .study import load_study
    from .study.methods import ALL_ORDERS, TOP_ORDER
    from .study.scene import build_scene
    from .study.training import train_config

    config = load_study(args.study, imports=_imports(args, args.study))
    cells = {c.name: c for c in config.cells}
    if args.cell is not None and args.cell not in cells:
        raise ConfigError(f"{args.study}: no sweep cell {args.cell!r}; the cells are {list(cells)}")
    scene = build_scene(config, cells[args.cell] if args.cell else config.cells[0])
    training = ALL_ORDERS if args.orders == "all" else TOP_ORDER
    train_cfg = train_config(scene, training)
    path = fit_log(args.log, scene.nominal_filter, train_cfg, out=args.out, time=args.time, state=args.state,
                   control=args.control, run=args.run, epochs=args.epochs)
    from .learning.checkpoint import read_checkpoint

    windows = read_checkpoint(path)[1].get("diff_windows") or []
    print(f"{len(scene.cbfs)} residual(s) ({', '.join(s.label for s in config.barriers_of(scene.cell))}, "
          f"orders={training.orders}, {train_cfg.diff_method} half-width {windows}) -> {path}")
    print(fit_usage(args.study, args.cell, path))
    return 0


def fit_usage(study: str, cell: str | None, checkpoint: Path) -> str:
    """The Python that drives the nominal filter of ``study`` with the residuals ``hocbf fit`` wrote."""
    pick = f"[c for c in config.cells if c.name == {cell!r}][0]" if cell else "config.cells[0]"
    return f"""use it (Python):
    from hocbf.learning import load_residuals
    from hocbf.study import load_study
    from hocbf.study.scene import build_scene

    config = load_study({str(study)!r})
    scene = build_scene(config, {pick})
    safety = scene.nominal_filter.with_residuals(load_residuals({str(checkpoint)!r}, scene.cbfs))
    # safety(x, t) -> the filtered control u: (B, m) for states x: (B, n), times t: (B,)"""


def _new_study(args: argparse.Namespace) -> int:
    from .study.template import study_template, write_study

    _import_now(args, None if args.out is None else Path(args.out).parent)
    text = study_template(args.system, imports=args.imports)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = write_study(args.out, text, force=args.force)
    print(f"{out}: a study of {args.system!r}; try it with: hocbf run {out} --quick")
    return 0


def _schema(args: argparse.Namespace) -> int:
    import json

    from .study.schema import json_schema, reference_markdown

    print(reference_markdown().rstrip("\n") if args.markdown else json.dumps(json_schema(), indent=2))
    return 0


def _train_policy(args: argparse.Namespace) -> int:
    try:
        from .envs.train import DEFAULT_STEPS, goal_rate, train_policy
    except ModuleNotFoundError as exc:  # the rl extra is missing: the message names it
        raise ConfigError(str(exc)) from exc

    _import_now(args, args.study)
    from .envs.train import load_callback

    from .envs import Reward

    steps = DEFAULT_STEPS if args.steps is None else args.steps
    callbacks = [load_callback(spec) for spec in args.callback]
    weight = args.intervention_penalty
    if not 0 <= weight < float("inf"):
        raise ConfigError(f"--intervention-penalty must be a finite number >= 0, got {weight}")
    reward = Reward(intervention=weight)
    report = train_policy(args.study, out=args.out, algo=args.algo, steps=steps, seed=args.seed,
                          shield=args.shield, cell=args.cell, progress=not args.no_progress, callbacks=callbacks,
                          log=args.log, log_formats=args.log_format, starts=args.starts, reward=reward,
                          workspace_margin=args.workspace_margin)
    print(report.summary())
    reached, safe = goal_rate(args.study, report.path, report.algo, cell=args.cell)
    print(f"{report.path}: deterministic, unfiltered, from the study's evaluation starts: goal reached "
          f"{reached:.0%}, safe {safe:.0%}")
    return 0


def _import_option(command: argparse.ArgumentParser, near: str) -> None:
    """The ``--import`` option, the same on every command."""
    command.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                         help=f"import MODULE first (repeatable), a module that calls hocbf.register: MODULE.py next "
                              f"to {near}, else in the current folder, else a module on the Python path")


def parser() -> argparse.ArgumentParser:
    """The argument parser of ``hocbf``."""
    from . import __version__

    p = argparse.ArgumentParser(prog="hocbf", description=DESCRIPTION)
    p.add_argument("--version", action="version", version=f"hocbf {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a study file (TOML); prints the results table")
    run.add_argument("study", help="the study file, e.g. studies/experiment3.toml")
    run.add_argument("--out", help="output folder (default: runs/<study name>[-quick])")
    run.add_argument("--resume", action="store_true", help="skip the cells already finished in --out")
    run.add_argument("--force", action="store_true",
                     help="with --resume: resume even where the imported code or a named file (a policy zip) "
                          "changed since the finished cells ran (it says what changed)")
    run.add_argument("--overwrite", action="store_true",
                     help="write into --out even if it holds another study's results or other files (those files "
                          "are kept, but results.* are replaced)")
    run.add_argument("--executor", choices=("local", "ray"),
                     help="where the cells run: local processes or a Ray cluster (default: the study's [executor] "
                          "kind, else local)")
    run.add_argument("--workers", type=int, metavar="N", help="local: cells run in this many processes (default 1)")
    run.add_argument("--address", metavar="ADDR",
                     help="ray: the cluster's address, HEAD:6379 or ray://HEAD:10001 (default: RAY_ADDRESS, else "
                          "the cluster started on this machine)")
    run.add_argument("--ray-cpus-per-task", type=float, metavar="CPUS",
                     help="ray: CPUs each cell's task holds (default 1)")
    run.add_argument("--ray-gpus-per-task", type=float, metavar="GPUS",
                     help="ray: GPUs each cell's task holds, fractions share one (default 0)")
    run.add_argument("--quick", action="store_true", help="a small smoke version of the study (seconds)")
    run.add_argument("--no-progress", action="store_true",
                     help="no progress output (without a terminal it is one plain line per finished cell)")
    run.add_argument("--no-plot", action="store_true", help="skip the PNG figures drawn at the end")
    _import_option(run, "the study file")
    run.set_defaults(func=_run)

    schema = sub.add_parser("schema", help="the JSON Schema of study files (for taplo / Even Better TOML)")
    schema.add_argument("--markdown", action="store_true", help="the reference table of docs/studies.md instead")
    schema.set_defaults(func=_schema)

    plug = sub.add_parser("plugins", help="every registered plugin per group, with where it comes from")
    plug.set_defaults(func=_plugins)

    plot = sub.add_parser("plot", help="figures (PNG + PDF) of a finished run into OUT/figures")
    plot.add_argument("out", help="the run's output folder (holds results.parquet)")
    plot.add_argument("--format", nargs="+", default=["png", "pdf"], help="file formats (default: png pdf)")
    plot.add_argument("--animate", action="store_true",
                      help="also a GIF per cell: one rollout per method, the obstacles moving (figures/*.gif)")
    _import_option(plot, "the run folder")
    plot.set_defaults(func=_plot)

    render = sub.add_parser("render", help="frames of one recorded rollout of a finished run (PNG strip or GIF): "
                                           "MuJoCo's offscreen renderer on a MuJoCo plant, else matplotlib")
    render.add_argument("out", help="the run's output folder (holds trajectories/)")
    render.add_argument("--cell", help="the sweep cell (default: the first)")
    render.add_argument("--start", type=int, help="the evaluation start, 0 to starts-1 (default: the first one "
                                                  "unsafe under nominal)")
    render.add_argument("--method", action="append", metavar="METHOD",
                        help="a method to draw, repeatable, one row (PNG) or panel (GIF) each (default: nominal and "
                             "learned)")
    render.add_argument("--format", choices=("png", "gif"), default="png",
                        help="png: a strip of frames, each collision's deepest point among them; gif: an animation "
                             "(default png)")
    render.add_argument("--frames", type=int, help="frames (default: 6 in a strip, 60 in a GIF)")
    render.add_argument("--to", metavar="FILE",
                        help="the file to write (default: OUT/figures/render-<cell>-start<i>.<format>; a folder: "
                             "that file name in it; a name without a suffix gets .<format>)")
    _import_option(render, "the run folder")
    render.set_defaults(func=_render)

    fit = sub.add_parser("fit", help="learn residuals from a logged robot run (CSV), with a study file's "
                                      "system, barriers, chain and [train] settings")
    fit.add_argument("log", help="the log: a CSV of time, state and control columns")
    fit.add_argument("--study", required=True, help="the study file that describes the nominal model and barriers")
    fit.add_argument("--cell", help="the sweep cell whose barriers to use (default: the first)")
    fit.add_argument("--orders", choices=("all", "top"), default="all", help="orders to learn (default: all)")
    fit.add_argument("--out", help="the checkpoint to write (default: residuals.pt)")
    fit.add_argument("--time", default="t", help="the time column (default: t)")
    fit.add_argument("--state", nargs="+", help="the state columns (default: the system's names, else x0 x1 ...)")
    fit.add_argument("--control", nargs="+", help="the control columns (default: the system's names, else u0 ...)")
    fit.add_argument("--run", default="run", help="the column of recording ids, if any (default: run)")
    fit.add_argument("--epochs", type=int, help="passes over the log (default: the study's epochs x rounds)")
    _import_option(fit, "the study file")
    fit.set_defaults(func=_fit)

    train = sub.add_parser("train-policy", help="train a go-to-goal policy (TRPO, the paper's, or PPO) on a study's "
                                                "env, for [controller] name = \"policy\" (extra rl)")
    train.add_argument("study", help="the study file whose system, goal, starts, dt and steps make the env")
    train.add_argument("--algo", choices=("TRPO", "PPO"), default="TRPO", help="the algorithm (default TRPO)")
    train.add_argument("--steps", type=int, default=TRAIN_STEPS,
                       help=f"environment steps (default {TRAIN_STEPS})")
    train.add_argument("--out", default="policy.zip", help="the policy file to write (default: policy.zip; NAME is "
                                                           "NAME.zip, a folder DIR is DIR/policy.zip)")
    train.add_argument("--seed", type=int, default=0, help="the seed: the same seed gives the same policy (default 0)")
    train.add_argument("--cell", help="train on this sweep cell's plant (default: the nominal model)")
    train.add_argument("--shield", action="store_true",
                       help="train inside SafetyFilterWrapper: the study's nominal filter shields exploration")
    train.add_argument("--starts", choices=TRAIN_STARTS, default="study",
                       help="where episodes start: study (the study's [sampler], default) or workspace (uniform over "
                            "the [plot] window, any heading, outside every obstacle: a policy to be filtered then "
                            "learns to recover from the states the filter pushes it into)")
    train.add_argument("--workspace-margin", type=float, default=WORKSPACE_MARGIN, metavar="F",
                       help="with --starts workspace: grow the [plot] window by F of its width and height on every "
                            f"side (default {WORKSPACE_MARGIN}: a filter can push the robot out of the window)")
    train.add_argument("--intervention-penalty", type=float, default=0.0, metavar="W",
                       help="with --shield: subtract W*|u_filtered - u_policy|^2 from each step's reward (default 0)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument("--log", metavar="DIR", help="SB3's training log into DIR (progress.csv; see --log-format)")
    train.add_argument("--log-format", nargs="+", default=["csv"], metavar="FORMAT",
                       help="formats of --log: csv, tensorboard (event files for tensorboard --logdir DIR), json, "
                            "log, stdout (default csv)")
    train.add_argument("--callback", action="append", default=[], metavar="MODULE:NAME",
                       help="an SB3 callback to run during training (repeatable): a BaseCallback subclass or "
                            "factory; MODULE may be a file given with --import")
    _import_option(train, "the study file")
    train.set_defaults(func=_train_policy)

    new = sub.add_parser("new-study", help="print (or write) a commented study file for a registered system")
    new.add_argument("--system", required=True, help="a systems plugin, e.g. unicycle (see: hocbf plugins)")
    new.add_argument("--out", help="write the file here instead of printing it")
    new.add_argument("--force", action="store_true", help="replace --out if it exists")
    _import_option(new, "--out")
    new.set_defaults(func=_new_study)
    return p


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second BrokenPipeError."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _one_line_warnings(command: str) -> tuple[Callable[..., str], Callable[..., None]]:
    """Warnings print as ``hocbf COMMAND: warning: Category: message``, without the source line under them, and
    above a running progress bar (tqdm.write), not into it; returns the formatter and the printer it replaced."""
    from .study.progress import say

    previous = warnings.formatwarning, warnings.showwarning
    warnings.formatwarning = lambda message, category, *_args, **_kw: (
        f"hocbf {command}: warning: {category.__name__}: {message}\n")

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        say(warnings.formatwarning(message, category, filename, lineno, line), file)

    if hasattr(sys.stderr, "isatty") and sys.stderr.isatty():  # a bar is drawn only on a terminal
        warnings.showwarning = show
    return previous


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hocbf`` console script; a `HocbfError` prints one line and exits 2."""
    args = parser().parse_args(argv)
    previous = _one_line_warnings(args.command)
    try:
        return args.func(args)
    except HocbfError as exc:
        print(f"hocbf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hocbf {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `hocbf plugins | head`: the reader left; say nothing more
        _silence_stdout()
        return 141
    finally:
        warnings.formatwarning, warnings.showwarning = previous


if __name__ == "__main__":
    sys.exit(main())
