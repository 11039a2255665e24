"""The ``pourfeel`` command line: thin commands over the library.

Every command has ``--help``, prints readable output, and takes ``--json`` where a script would
want the numbers. Errors a user can cause print one clear line and exit with status 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from typer.core import TyperGroup

from pourfeel import fastexit
from pourfeel.errors import PourfeelError

EXIT_BAD_INPUT = 2
"""Exit status of a refused command line (bad value, contradictory options, bad path): nothing ran."""
EXIT_FAILED = 1
"""Exit status when the work ran but part of it failed (failed trials, an output that could not
be written after all); what finished is kept and, with --json, under "result"."""


def _error_line(message: str) -> None:
    """Print ``error: message`` on stderr as exactly one line (never wrapped, newlines folded)."""
    line = " ".join(part.strip() for part in str(message).splitlines() if part.strip())
    err.print(f"[bold red]error:[/] {escape(line)}")


def _error_json(message: str, code: int, result: Any = None) -> None:
    doc: dict[str, Any] = {"error": " ".join(str(message).split("\n")), "exit_code": code}
    if result is not None:
        doc["result"] = result
    _json(doc)


class _Group(TyperGroup):
    """The root command group: usage errors (a value of the wrong type, an unknown option, a
    missing argument) become one ``error:`` line and exit 2, with ``{"error", "exit_code"}`` on
    stdout when ``--json`` was given, instead of a framed box."""

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:
        argv = list(sys.argv[1:] if args is None else args)
        fastexit.register()
        if not standalone_mode:
            return super().main(argv, prog_name, complete_var, standalone_mode=False, **extra)
        try:  # typer >= 0.20 ships its own copy of click
            from typer._click.exceptions import ClickException, NoArgsIsHelpError
        except ImportError:  # pragma: no cover - older typer over click
            from click.exceptions import ClickException, NoArgsIsHelpError
        Abort = typer.Abort

        # an empty value would reach a path option as Path("") == "." and write into the current
        # folder; no option or argument of pourfeel means anything by an empty string
        for i, a in enumerate(argv):
            if not isinstance(a, str):
                continue
            opt, eq, val = a.partition("=")
            if a == "" or (eq and opt.startswith("--") and val == ""):
                prev = str(argv[i - 1]) if i > 0 else ""
                where = opt if eq else (prev if prev.startswith("-") else "an argument")
                msg = f"{where} is empty; give a value (a path: use '.' for the current folder)"
                _error_line(msg)
                if "--json" in argv:
                    _error_json(msg, EXIT_BAD_INPUT)
                sys.exit(EXIT_BAD_INPUT)

        try:
            rv = super().main(argv, prog_name, complete_var, standalone_mode=False, **extra)
        except NoArgsIsHelpError as exc:  # a bare group (`pourfeel world`): its help, as a request
            sys.stdout.write(exc.format_message() + "\n")
            sys.exit(0)
        except ClickException as exc:
            ctx = getattr(exc, "ctx", None)
            hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            _error_line(exc.format_message() + hint)
            if "--json" in argv:
                _error_json(exc.format_message(), exc.exit_code)
            sys.exit(exc.exit_code)
        except Abort:
            _error_line("aborted")
            sys.exit(EXIT_FAILED)
        except OSError as exc:  # a file problem no command foresaw: still one line, no traceback
            what = f" {exc.filename}" if exc.filename else ""
            _error_line(f"{exc.strerror or exc}:{what}")
            if "--json" in argv:
                _error_json(f"{exc.strerror or exc}:{what}", EXIT_FAILED)
            sys.exit(EXIT_FAILED)
        sys.exit(rv if isinstance(rv, int) else 0)


# help texts are plain text: units in square brackets ("[ml]") must show, not be read as markup
app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Pour an exact amount of liquid by feel: joint torques and tactile fingertips in a simulated "
    "Kinova Gen3 cell (reproducing 'Pouring by Feel', Piacenza, Lee, Isler).",
)
world_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect and export the simulated world.")
dataset_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect a collected dataset.")
app.add_typer(world_app, name="world")
app.add_typer(dataset_app, name="dataset")

console = Console()
err = Console(stderr=True, soft_wrap=True, highlight=False)  # soft wrap: an error stays one line

WorldOpt = Annotated[Path | None, typer.Option("--world", help="TOML file overriding world parameters.")]
ArmOpt = Annotated[str | None, typer.Option("--arm", help="Robot arm of the cell: gen3 | fr3 (overrides the world file's [arm] name; default gen3).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")]
CampaignRayOpt = Annotated[str | None, typer.Option("--ray", help="Collect the campaign(s) on Ray: auto (a running cluster), local (a new instance here) or HOST:PORT; training and evaluation stay on this machine (--workers). Needs pip install -e \".[ray]\".")]
StopOpt = Annotated[str, typer.Option("--stop", help="Closed loop: when to stop: paper (the feedback reaches the target) | predictive (the feedback plus the water predicted still to land; beyond the paper).")]
ApproachOpt = Annotated[str, typer.Option("--approach", help="Closed loop: how to reach the flow onset: paper (slow tilt from upright) | fast (a fast tilt to a margin short of the source's onset angle; beyond the paper).")]


def _controller(stop: str, approach: str) -> Any:
    """The pour controller's settings for ``--stop`` / ``--approach`` (checked: one line if not valid)."""
    from pourfeel.control.controller import ControllerParams

    for opt, value, valid in (("--stop", stop, ("paper", "predictive")), ("--approach", approach, ("paper", "fast"))):
        if value not in valid:
            raise PourfeelError(f"{opt} {value!r} is not valid; valid values are {' | '.join(valid)}")
    return ControllerParams(stop=stop, approach=approach)
_RERUN_HELP = ("Live view in Rerun (the rerun extra): 'viewer' starts the Rerun viewer (or uses the one "
               "running), rerun+http://HOST:PORT/proxy streams to a running viewer, ")
RerunOpt = Annotated[str | None, typer.Option("--rerun", metavar="viewer|URL|FILE.rrd", help=_RERUN_HELP + "FILE.rrd records the pour (open it with `rerun FILE.rrd`).")]
RerunManyOpt = Annotated[str | None, typer.Option("--rerun", metavar="viewer|URL|FOLDER", help=_RERUN_HELP + "a FOLDER records one .rrd per pour.")]


def _fail(exc: Exception | str, as_json: bool = False, *, code: int = EXIT_BAD_INPUT, result: Any = None) -> NoReturn:
    """Print the one error line (and with ``as_json`` the error object on stdout) and exit."""
    _error_line(str(exc))
    if as_json:
        _error_json(str(exc), code, result)
    raise typer.Exit(code)


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the option ``name`` (its parameter name) was given, not left at its default."""
    src = ctx.get_parameter_source(name)
    return src is not None and src.name not in ("DEFAULT", "DEFAULT_MAP")


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool, unit: str) -> str:
    fmt = "{:g}".format
    if lo is None and hi is None:
        return "any finite number" + (f" [{unit}]" if unit else "")
    if lo is not None and hi is not None:
        text = f"{'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"
    elif lo is not None:
        text = f"{'>' if lo_open else '>='} {fmt(lo)}"
    else:
        text = f"{'<' if hi_open else '<='} {fmt(hi)}"
    return text + (f" {unit}" if unit else "")


def _number(option: str, value: float | None, lo: float | None = None, hi: float | None = None, *,
            lo_open: bool = False, hi_open: bool = False, unit: str = "") -> float | None:
    """``value`` if finite and in range (None passes), else a PourfeelError naming ``option``."""
    if value is None:
        return None
    valid = _range_text(lo, hi, lo_open, hi_open, unit)
    if not math.isfinite(value):
        raise PourfeelError(f"{option} {value}: give a finite number; valid range is {valid}")
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and (value >= hi if hi_open else value > hi)
    if below or above:
        raise PourfeelError(f"{option} {value:g} is out of range; valid range is {valid}")
    return value


def _integer(option: str, value: int | None, lo: int, hi: int, unit: str = "") -> int | None:
    if value is not None and not lo <= value <= hi:
        top = "2**63 - 1" if hi == 2**63 - 1 else str(hi)
        raise PourfeelError(f"{option} {value} is out of range; valid range is {lo} .. {top}"
                            + (f" {unit}" if unit else ""))
    return value


def _seed(option: str, value: int | None) -> int | None:
    from pourfeel.evaluation.runner import SEED_MAX

    return _integer(option, value, 0, SEED_MAX)


def _workers(option: str, value: int | None) -> int | None:
    from pourfeel.evaluation.runner import check_workers

    if value is None:
        return None
    try:
        return check_workers(value, option)
    except PourfeelError as exc:
        raise PourfeelError(f"{exc}; leave it out for one per core") from None


def _param_range(cls: type, name: str) -> tuple[float | None, float | None, str]:
    """The documented [lo, hi] and unit of a parameter dataclass field."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.metadata.get("lo"), f.metadata.get("hi"), f.metadata.get("unit", "")


def _contradiction(first: str, second: str, why: str = "") -> PourfeelError:
    return PourfeelError(f"{first} and {second} contradict each other{': ' + why if why else ''}; give one")


def _json(obj: Any) -> None:
    from pourfeel.config import json_safe

    sys.stdout.write(json.dumps(json_safe(obj), indent=2) + "\n")


def _world(path: Path | None, arm: str | None = None):
    from pourfeel.sim.world import load_world

    if arm is not None:
        from pourfeel.sim.arms import ARM_NAMES

        if arm not in ARM_NAMES:
            raise PourfeelError(f"--arm {arm!r} is not an arm pourfeel knows; valid arms are {', '.join(ARM_NAMES)}")
        if arm == "fr3":
            from pourfeel.sim.arms.fr3 import fr3_mjcf_path

            fr3_mjcf_path()  # one line naming the extra to install when franky-sim is missing
    try:
        return load_world(str(path) if path else None, arm)
    except UnicodeDecodeError:
        raise PourfeelError(f"--world {path}: not a text (TOML) file") from None
    except OSError as exc:
        raise PourfeelError(f"--world {path}: cannot read it ({exc.strerror or exc})") from None


def _live(value: str | None, *, many: bool):
    """``--rerun``'s target, checked before any work (rerun-sdk installed, the output place, a
    viewer's address answering); None without the option. Its viewer starts with ``.start()``."""
    if value is None:
        return None
    from pourfeel.live import check_target

    return check_target(value, many=many)


def _location(value: str | None, xy: list[float] | None):
    if xy:
        if len(xy) != 2:
            raise PourfeelError(f"--receiver-xy takes two numbers X Y [m] (pass it twice), got {len(xy)}")
        return (float(xy[0]), float(xy[1]))
    return value or "trained"


# --------------------------------------------------------------------------------------- pour
@app.command()
def pour(
    ctx: typer.Context,
    source_ml: Annotated[float, typer.Option(help="Water in the source container [ml], > 0 and up to what the container holds (503 by default).")] = 220.0,
    target_ml: Annotated[float | None, typer.Option(help="Volume to pour [ml], in (0, --source-ml] (closed loop; required there).")] = None,
    speed_mlps: Annotated[float, typer.Option(help="Pour rate [ml/s], 1.0 to 509.7 (the controller's 0.01 to 5 N/s; closed loop).")] = 45.0,
    feedback: Annotated[str, typer.Option(help="Closed loop: ft | analytical-fz | tactile | proprioceptive | multimodal | hybrid (learned ones need --models).")] = "ft",
    models: Annotated[Path | None, typer.Option(help="Closed loop: folder of trained estimators (for learned feedback).")] = None,
    location: Annotated[str, typer.Option(help="Named receiver location: trained | novel_left | novel_right (or --receiver-xy, not both).")] = "trained",
    receiver_xy: Annotated[list[float] | None, typer.Option(help="Receiver centre X Y [m] instead of a named location (pass twice: --receiver-xy 0.5 --receiver-xy 0.1).")] = None,
    grasp: Annotated[str, typer.Option(help="Named grasp: trained | novel_high | novel_low.")] = "trained",
    kp: Annotated[float | None, typer.Option(help="Closed loop: PID P gain [(rad/s)/N], 0 to 20.")] = None,
    ki: Annotated[float | None, typer.Option(help="Closed loop: PID I gain [(rad/s)/(N s)], 0 to 20.")] = None,
    kd: Annotated[float | None, typer.Option(help="Closed loop: PID D gain [(rad/s)/(N/s)], 0 to 2.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the trial's noise and grasp perturbation, 0 .. 2**63-1.")] = 0,
    open_loop: Annotated[bool, typer.Option("--open-loop", help="Tilt at constant speed instead of closing the loop.")] = False,
    tilt_speed_dps: Annotated[float, typer.Option(help="Open loop: wrist tilt speed [deg/s], 0.1 to 70 (the wrist's limit).")] = 5.0,
    max_tilt_deg: Annotated[float | None, typer.Option(help="Open loop: tilt to this angle [deg], in (0, 150] (default 90; or --pour-ml, not both).")] = None,
    pour_ml: Annotated[float | None, typer.Option(help="Open loop: tilt until this volume has left the source [ml], in (0, --source-ml].")] = None,
    world: WorldOpt = None,
    arm: ArmOpt = None,
    robot: Annotated[str | None, typer.Option("--robot", help="Pour on a real arm instead of the simulated cell: franka:HOST (an FR3 through franky-control, or `pourfeel serve franka`'s address) or kortex:HOST (a Kinova Gen3 through Kinova's kortex_api wheel; login from KORTEX_USER / KORTEX_PASSWORD or a prompt). Feedback analytical-fz or proprioceptive.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="With --robot: print the planned waypoints and limits, move nothing.")] = False,
    plot: Annotated[Path | None, typer.Option(help="Write a plot of the pour's signals to this file (.png, .pdf or .svg; folders created).")] = None,
    stop: StopOpt = "paper",
    approach: ApproachOpt = "paper",
    rerun: RerunOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """One pour in the simulated cell (closed loop by default; --open-loop for a constant tilt).

    Exits 2 (one error line, nothing run) when a value is out of range or options contradict
    each other (closed-loop options with --open-loop, or the reverse).

    \b
    Examples:
      pourfeel pour --feedback ft --source-ml 220 --target-ml 120 --speed-mlps 45
      pourfeel pour --open-loop --tilt-speed-dps 5 --source-ml 220 --max-tilt-deg 80 --plot pour.png
    """
    from pourfeel.pour import closed_loop_pour, load_models_dir, open_loop_pour

    try:
        if arm is not None and not open_loop:  # a tactile source on an arm without BioTacs: say so first
            from pourfeel.pour import check_feedback_for_arm

            check_feedback_for_arm(feedback, _world(world, arm))
        _check_pour_options(ctx, open_loop=open_loop, source_ml=source_ml, target_ml=target_ml,
                            speed_mlps=speed_mlps, feedback=feedback, models=models, kp=kp, ki=ki, kd=kd,
                            seed=seed, tilt_speed_dps=tilt_speed_dps, max_tilt_deg=max_tilt_deg,
                            pour_ml=pour_ml, receiver_xy=receiver_xy)
        cp = _controller(stop, approach)
        if dry_run and rerun is not None:
            raise _contradiction("--dry-run", "--rerun", "a dry run pours nothing to show")
        live = _live(rerun, many=False)
        if robot is not None or dry_run:
            return _robot_pour(robot, dry_run, world=world, source_ml=source_ml, target_ml=target_ml,
                               speed_mlps=speed_mlps, feedback=feedback, models=models,
                               location=_location(location, receiver_xy), grasp=grasp, open_loop=open_loop,
                               plot=plot, as_json=as_json, controller=cp, live=live)
        if plot is not None:
            from pourfeel.evaluation.figures import PLOT_SUFFIXES
            from pourfeel.outputs import check_output_file

            check_output_file(plot, option="--plot", suffixes=PLOT_SUFFIXES)
        w = _world(world, arm)
        _check_source_fits(w, source_ml)
        loc = _location(location, receiver_xy)
        from pourfeel.live import maybe_open

        if live is not None:
            live.start()
        with maybe_open(live, f"pour ({'open loop' if open_loop else feedback})") as view:
            if open_loop:
                res = open_loop_pour(w, source_ml=source_ml, tilt_speed_dps=tilt_speed_dps,
                                     max_tilt_deg=max_tilt_deg, pour_ml=pour_ml, location=loc, grasp=grasp,
                                     seed=seed, record=plot is not None, view=view)
            else:
                res = closed_loop_pour(w, source_ml=source_ml, target_ml=target_ml, speed_mlps=speed_mlps,
                                       feedback=feedback, models=load_models_dir(models), location=loc,
                                       grasp=grasp, seed=seed, kp=kp, ki=ki, kd=kd, controller=cp,
                                       record=plot is not None, view=view)
    except PourfeelError as exc:
        _fail(exc, as_json)
    out = res.to_json()
    written = None
    if plot is not None:
        from pourfeel.evaluation.figures import plot_pour

        try:
            written = plot_pour(res, plot)
        except (PourfeelError, OSError) as exc:  # the pour is done: keep its numbers
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            if not as_json:
                _print_pour(out)
            _fail(f"the pour ran, but its plot could not be written to {plot}: {why}", as_json,
                  code=EXIT_FAILED, result=out)
    if as_json:
        _json(out)
        return
    _print_pour(out)
    if written is not None:
        console.print(f"plot written to {written}", markup=False, highlight=False)
    if live is not None and live.file is not None:
        console.print(f"Rerun recording written to {live.file}", markup=False, highlight=False)


def _print_pour(out: dict[str, Any]) -> None:
    t = Table(title=f"pour ({out['feedback']})", show_header=False)
    for k, v in out.items():
        t.add_row(k, f"{v:.2f}" if isinstance(v, float) else str(v))
    console.print(t)


_CLOSED_LOOP_ONLY = (("target_ml", "--target-ml"), ("speed_mlps", "--speed-mlps"), ("feedback", "--feedback"),
                     ("models", "--models"), ("kp", "--kp"), ("ki", "--ki"), ("kd", "--kd"), ("stop", "--stop"),
                     ("approach", "--approach"))
_OPEN_LOOP_ONLY = (("tilt_speed_dps", "--tilt-speed-dps"), ("max_tilt_deg", "--max-tilt-deg"), ("pour_ml", "--pour-ml"))
MAX_TILT_DEG = 150.0
"""Largest open-loop tilt [deg] (``open_loop_pour``'s range)."""
TILT_SPEED_DPS = (0.1, 70.0)
"""Open-loop tilt speed range [deg/s]: 70 deg/s is the Gen3 wrist's limit."""


def _check_pour_options(ctx: typer.Context, *, open_loop: bool, source_ml: float, target_ml: float | None,
                        speed_mlps: float, feedback: str, models: Path | None, kp: float | None,
                        ki: float | None, kd: float | None, seed: int, tilt_speed_dps: float,
                        max_tilt_deg: float | None, pour_ml: float | None,
                        receiver_xy: list[float] | None) -> None:
    """Every ``pourfeel pour`` value and option combination, before anything is built."""
    from pourfeel.control.controller import ControllerParams
    from pourfeel.control.pid import PIDGains
    from pourfeel.pour import FEEDBACKS, LEARNED
    from pourfeel.units import newton_to_ml

    if open_loop:
        for name, opt in _CLOSED_LOOP_ONLY:
            if _given(ctx, name):
                raise PourfeelError(f"{opt} is for closed-loop pours and --open-loop was given; drop one of them "
                                    "(open loop takes --tilt-speed-dps and --max-tilt-deg or --pour-ml)")
    else:
        for name, opt in _OPEN_LOOP_ONLY:
            if _given(ctx, name):
                raise PourfeelError(f"{opt} is for open-loop pours; add --open-loop or drop {opt}")
    if _given(ctx, "location") and receiver_xy:
        raise _contradiction("--location", "--receiver-xy", "both place the receiver")
    if max_tilt_deg is not None and pour_ml is not None:
        raise _contradiction("--max-tilt-deg", "--pour-ml", "both say when the open-loop tilt stops")
    _number("--source-ml", source_ml, 0.0, None, lo_open=True, unit="ml")
    _seed("--seed", seed)
    if receiver_xy:
        if len(receiver_xy) != 2:
            raise PourfeelError(f"--receiver-xy takes two numbers X Y [m] (pass it twice), got {len(receiver_xy)}")
        for v in receiver_xy:  # reachability is the inverse kinematics' to say
            _number("--receiver-xy", v, unit="m")
    if open_loop:
        _number("--tilt-speed-dps", tilt_speed_dps, *TILT_SPEED_DPS, unit="deg/s (the wrist's limit is 70)")
        _number("--max-tilt-deg", max_tilt_deg, 0.0, MAX_TILT_DEG, lo_open=True, unit="deg")
        _number("--pour-ml", pour_ml, 0.0, source_ml, lo_open=True, unit="ml (up to --source-ml)")
        return
    if target_ml is None:
        raise PourfeelError("a closed-loop pour needs --target-ml [ml] (or use --open-loop)")
    _number("--target-ml", target_ml, 0.0, None, lo_open=True, unit="ml")
    if target_ml > source_ml:
        raise PourfeelError(f"--target-ml {target_ml:g} is more than the source holds (--source-ml {source_ml:g}); "
                            "valid targets are in (0, source] ml")
    lo, hi, _ = _param_range(ControllerParams, "pour_rate_nps")
    _number("--speed-mlps", speed_mlps, round(newton_to_ml(lo), 1), round(newton_to_ml(hi), 1), unit="ml/s")
    if feedback not in FEEDBACKS:
        raise PourfeelError(f"--feedback {feedback!r} is not valid; valid feedback sources are {list(FEEDBACKS)}")
    if feedback in LEARNED and models is None:
        raise PourfeelError(f"--feedback {feedback} needs a trained estimator: give --models DIR "
                            "(from `pourfeel train`)")
    for name, value in (("kp", kp), ("ki", ki), ("kd", kd)):
        glo, ghi, unit = _param_range(PIDGains, name)
        _number(f"--{name}", value, glo, ghi, unit=unit)


def _check_source_fits(world: Any, source_ml: float) -> None:
    """Refuse a source volume above what the world's source container holds [ml]."""
    from pourfeel.sim.container import Container
    from pourfeel.units import m3_to_ml

    cap = m3_to_ml(Container(world.source_container).total_volume)
    if source_ml > cap:
        raise PourfeelError(f"--source-ml {source_ml:g} is more than the source container holds; "
                            f"valid range is (0, {math.floor(cap * 10) / 10:g}] ml")


# -------------------------------------------------------------------------------------- world
@world_app.command("info")
def world_info(world: WorldOpt = None, arm: ArmOpt = None, as_json: JsonOpt = False) -> None:
    """Print the effective world and sensor parameters (defaults plus --world overrides)."""
    from pourfeel.config import describe, flatten

    try:
        w = _world(world, arm)
    except PourfeelError as exc:
        _fail(exc, as_json)
    if as_json:
        _json(flatten(w))
        return
    t = Table(title="world parameters")
    for col in ("key", "value", "unit", "meaning"):
        t.add_column(col, overflow="fold")
    for row in describe(w):
        t.add_row(row["key"], str(row["value"]), row["unit"], row["doc"])
    console.print(t)


@world_app.command("export-mjcf")
def world_export(
    path: Annotated[Path, typer.Argument(help="Output MJCF file.")],
    arm_only: Annotated[bool, typer.Option("--arm-only", help="Only the arm (no gripper, cup, cell).")] = False,
    location: Annotated[str, typer.Option(help="Receiver location of the cell.")] = "trained",
    grasp: Annotated[str, typer.Option(help="Grasp of the held cup.")] = "trained",
    world: WorldOpt = None,
    arm: ArmOpt = None,
) -> None:
    """Write the compiled (nominal) model as one MJCF file."""
    from pourfeel.outputs import atomic_write_text, check_output_file
    from pourfeel.sim.arm import build_arm_mjcf, compiled_mjcf
    from pourfeel.sim.scene import build_cell_mjcf

    try:
        check_output_file(path, option="PATH")
        w = _world(world, arm)
        cell = w.cell
        from pourfeel.sim.arms import arm_spec

        spec = arm_spec(w.arm)
        if arm_only:
            xml = build_arm_mjcf(cell.arm) if spec.name == "gen3" else spec.arm_only_mjcf(w.arm, cell)
        else:
            xml = build_cell_mjcf(cell, grasp, location, arm=None if spec.name == "gen3" else w.arm)
        text = compiled_mjcf(xml)
        written = atomic_write_text(path, text)
    except PourfeelError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(PourfeelError(f"cannot write {path}: {exc.strerror or exc}"), code=EXIT_FAILED)
    console.print(f"wrote {'arm' if arm_only else 'cell'} MJCF to {written} ({len(text)} bytes)",
                  markup=False, highlight=False)


# ------------------------------------------------------------------------------------ collect
@app.command()
def collect(
    out: Annotated[Path, typer.Option(help="Dataset folder (created, or resumed if it exists).")],
    trials: Annotated[int, typer.Option(help="Number of trials (paper: 250).")] = 250,
    workers: Annotated[int | None, typer.Option(help="Worker processes, 1 to 4 per core (default: one per core).")] = None,
    seed: Annotated[int, typer.Option(help="Campaign seed, 0 .. 2**63-1: trial i depends on (seed, i) only.")] = 0,
    world: WorldOpt = None,
    arm: ArmOpt = None,
    robot: Annotated[str | None, typer.Option("--robot", help="Collect on a real arm: kortex:HOST (with --scale; the operator is prompted between trials).")] = None,
    scale: Annotated[str | None, typer.Option("--scale", help="The receiver's scale on hardware: ati:HOST[:PORT] (an ATI NetF/T or Axia over RDT).")] = None,
    rerun: RerunManyOpt = None,
    ray: Annotated[str | None, typer.Option("--ray", help="Run the trials on Ray: auto (a running cluster), local (a new instance here, --workers CPUs) or HOST:PORT; the same files as without. Needs pip install -e \".[ray]\".")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Collect the paper's training campaign: randomised F/T-fed pours logged at 100 Hz.

    Run it again on the same folder to resume an interrupted campaign. With --ray on a cluster,
    --workers is the most trials at once (default: all its CPUs).
    """
    from pourfeel.data.campaign import CampaignInterrupted, CampaignParams
    from pourfeel.data.collect import collect as run
    from pourfeel.outputs import check_output_dir

    try:
        lo, hi, _ = _param_range(CampaignParams, "trials")
        _integer("--trials", trials, int(lo), int(hi))
        _seed("--seed", seed)
        if ray is not None and rerun is not None:
            raise _contradiction("--ray", "--rerun", "on a cluster the pours run on other nodes")
        target = _ray_target(ray, workers, robot)
        if target is None or target.local:
            _workers("--workers", workers)
        check_output_dir(out, option="--out")
        params = CampaignParams(trials=trials, seed=seed)
        live = _live(rerun, many=True)
        hw = _hardware_rig(robot, scale, "collect")
        if hw is not None:
            from pourfeel.hardware.trials import collect_hardware

            factory, sc, operator = hw
            if live is not None:
                live.start()
            report = collect_hardware(out, params, robot_factory=factory, scale=sc, world=_world(world, "gen3"),
                                      operator=operator, progress=False, live=live)
        else:
            w = _world(world, arm)
            if live is not None:
                live.start()
            on_ray = {} if target is None else {"ray": target}  # --workers is then inside the target
            report = run(out, params, w, workers=None if target else workers,
                         progress=not as_json, live=live, **on_ray)
    except CampaignInterrupted as exc:
        _fail(exc, as_json, code=130, result=exc.report.to_dict())
    except PourfeelError as exc:
        _fail(exc, as_json)
    except OSError as exc:
        _fail(f"cannot write the dataset {out}: {exc.strerror or exc} (what completed is kept; run again "
              "to resume)", as_json, code=EXIT_FAILED)
    summary = report.to_dict()
    if report.failed:
        if not as_json:
            console.print(summary)
        _fail(f"{len(report.failed)} of {report.planned} trials failed (recorded in {out}'s index; "
              "run the same command again to retry them)", as_json, code=EXIT_FAILED, result=summary)
    if as_json:
        _json(summary)
    else:
        console.print(summary)


def _ray_target(address: str | None, workers: int | None, robot: str | None):
    """The RayTarget of ``--ray`` (None without it); Ray missing is one line before any work."""
    if address is None:
        return None
    from pourfeel.data.cluster import RayTarget, check_address, load_ray

    check_address(address, "--ray")
    if robot is not None:
        raise _contradiction("--ray", "--robot", "a real arm's trials run on this machine")
    load_ray()
    if address == "local":
        return RayTarget(address, num_cpus=workers)
    from pourfeel.data.cluster import MAX_INFLIGHT

    _integer("--workers", workers, 1, MAX_INFLIGHT, "trials at once on the cluster")
    return RayTarget(address, max_inflight=workers)


@dataset_app.command("info")
def dataset_info(path: Annotated[Path, typer.Argument(help="Dataset folder.")], as_json: JsonOpt = False) -> None:
    """Summarise a dataset: trials, rows, rows per trial, size on disk, columns."""
    from pourfeel.data.dataset import Dataset

    try:
        s = Dataset.open(path).summary()
    except PourfeelError as exc:
        _fail(exc, as_json)
    if as_json:
        _json(s)
        return
    t = Table(title=f"dataset {path}", show_header=False)
    for k, v in s.items():
        if k == "columns":
            v = f"{len(v)} columns"
        if k == "bad_trials":  # one line per bad file: which, and why it does not count
            v = "\n".join(f"{b['file']}: {b['reason']}" for b in v) or "none"
        t.add_row(str(k), escape(str(v)))
    console.print(t)


# -------------------------------------------------------------------------------------- train
@app.command()
def train(
    ctx: typer.Context,
    data: Annotated[Path, typer.Option(help="Dataset folder (from `pourfeel collect`).")],
    out: Annotated[Path, typer.Option(help="Models folder to write (one sub-folder per estimator).")],
    estimators: Annotated[str, typer.Option(help="Comma-separated: tactile,proprioceptive,multimodal (the paper's) and hybrid (Analytical Fz with a learned, pose-independent correction).")] = "tactile,proprioceptive,multimodal,hybrid",
    epochs: Annotated[int, typer.Option(help="Training epochs (paper: 2000).")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the split, initialisation and shuffling.")] = 0,
    arm: Annotated[str | None, typer.Option("--arm", help="gen3 | fr3: the arm the dataset must come from (default: the dataset's own; fr3 data trains proprioceptive only).")] = None,
    workers: Annotated[int, typer.Option(help="Estimators trained at once, one process and one core each, 1 to 4 per core (the same weights as one after another).")] = 1,
    as_json: JsonOpt = False,
) -> None:
    """Train the paper's estimators (split by trial 210/20/20, Adam, step decay) and the hybrid one on a dataset."""
    from pourfeel.estimators.pipeline import KINDS, train_all
    from pourfeel.estimators.training import TrainConfig
    from pourfeel.outputs import check_output_dir

    try:
        kinds = [k.strip() for k in estimators.split(",") if k.strip()]
        from pourfeel.estimators.pipeline import dataset_arm, kinds_for_arm

        if arm is not None:
            _world(None, arm)  # a known arm (and its extra installed)
        if not _given(ctx, "estimators") and data.is_dir():  # the default: what the data's arm can train
            kinds = [k for k in kinds if k in kinds_for_arm(dataset_arm(data))]
        bad = [k for k in kinds if k not in KINDS]
        if bad or not kinds:
            raise PourfeelError(f"--estimators {estimators!r}: unknown {bad or 'empty list'}; valid estimators "
                                f"are {','.join(KINDS)} (comma-separated)")
        if len(set(kinds)) != len(kinds):
            raise PourfeelError(f"--estimators {estimators!r} names an estimator twice")
        lo, hi, _ = _param_range(TrainConfig, "epochs")
        _integer("--epochs", epochs, int(lo if lo is not None else 1), int(hi if hi is not None else 10**7))
        _seed("--seed", seed)
        from pourfeel.evaluation.runner import check_workers

        check_workers(workers, "--workers")
        if out.absolute() == data.absolute() or data.absolute() in out.absolute().parents:
            raise PourfeelError(f"--out {out} is inside the dataset folder --data {data}; the models would "
                                "become foreign files of the dataset: give another folder")
        check_output_dir(out, option="--out", folders=kinds)
        summary = train_all(data, out, kinds, epochs=epochs, seed=seed, progress=not as_json, arm=arm,
                            workers=workers)
    except PourfeelError as exc:
        _fail(exc, as_json)
    except OSError as exc:
        _fail(f"cannot write the models under {out}: {exc.strerror or exc}", as_json, code=EXIT_FAILED)
    if as_json:
        _json(summary)
    else:
        console.print(summary)


# ----------------------------------------------------------------------------------- evaluate
@app.command()
def evaluate(
    ctx: typer.Context,
    models: Annotated[Path | None, typer.Option(help="Models folder (from `pourfeel train`).")] = None,
    protocol: Annotated[str, typer.Option(help="table2 | novel-locations | novel-grasps (the paper's) | user (beyond the paper) | a TOML file.")] = "table2",
    out: Annotated[Path | None, typer.Option(help="Folder for metrics.json, tables and figures.")] = None,
    sources: Annotated[str, typer.Option(help="Comma-separated feedback sources.")] = "analytical-fz,tactile,proprioceptive,multimodal,ft",
    seed: Annotated[int, typer.Option(help="Evaluation seed, 0 .. 2**63-1.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes, 1 to 4 per core.")] = 1,
    world: WorldOpt = None,
    arm: ArmOpt = None,
    robot: Annotated[str | None, typer.Option("--robot", help="Evaluate on a real arm: kortex:HOST (with --scale; each pour weighed by it, the operator prompted between trials).")] = None,
    scale: Annotated[str | None, typer.Option("--scale", help="The receiver's scale on hardware: ati:HOST[:PORT].")] = None,
    stop: StopOpt = "paper",
    approach: ApproachOpt = "paper",
    rerun: RerunManyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Closed-loop pours of a protocol with every feedback source; Table I style results.

    Exits 0 when every pour ran, 1 when some could not (their reasons are in metrics.json), 2
    when the command line is refused before any pour.
    """
    from pourfeel.evaluation.cli_support import run_evaluate
    from pourfeel.outputs import ResultsNotWritten

    try:
        _seed("--seed", seed)
        _workers("--workers", workers)
        cp = _controller(stop, approach)
        from pourfeel.pour import check_feedback_for_arm, feedbacks_for

        w = _world(world, arm)
        srcs = [s.strip() for s in sources.split(",") if s.strip()]
        if not _given(ctx, "sources"):  # the default list: what the world's arm can use
            srcs = [s for s in srcs if s in feedbacks_for(w)]
        for s in srcs:
            if s in feedbacks_for(w) or s not in ("tactile", "multimodal"):
                continue
            check_feedback_for_arm(s, w)
        live = _live(rerun, many=True)
        hw = _hardware_rig(robot, scale, "evaluate")
        if hw is not None:
            if live is not None:
                live.start()
            result = _evaluate_on_hardware(hw, ctx, models, protocol, out, srcs, seed, _world(world, "gen3"),
                                           robot or "", as_json, cp, live)
        else:
            result = run_evaluate(models, protocol, out, srcs,
                                  seed, workers, w, progress=not as_json,
                                  console=console if not as_json else None, sources_given=_given(ctx, "sources"),
                                  controller=cp, live=live)
    except ResultsNotWritten as exc:  # the pours ran; the message says where their metrics are
        _fail(exc, as_json, code=EXIT_FAILED)
    except PourfeelError as exc:
        _fail(exc, as_json)
    for name, note in result.get("skipped", {}).items():
        if not as_json:
            err.print(f"skipped {name}: {note}", markup=False)
    failed = sum(int(r.get("failed") or 0) for r in result["sources"].values())
    total = sum(len(r.get("trials", ())) for r in result["sources"].values())
    if failed:
        _fail(f"{failed} of {total} pours could not run (see 'outcome' and 'detail' of their trials"
              f"{' in ' + str(out / 'metrics.json') if out is not None else ''})", as_json, code=EXIT_FAILED,
              result=result)
    if as_json:
        _json(result)


# ---------------------------------------------------------------------------------- reproduce
@app.command()
def reproduce(
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/reproduce"),
    quick: Annotated[bool, typer.Option("--quick", help="A small version (minutes): fewer trials and epochs.")] = False,
    workers: Annotated[int | None, typer.Option(help="Worker processes, 1 to 4 per core (default: one per core).")] = None,
    world: WorldOpt = None,
    arm: ArmOpt = None,
    ray: CampaignRayOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Everything, one command: collect, train, evaluate offline and in closed loop, write report.md.

    With --json, prints {"paths", "elapsed_s", "mode", "sources"} (the table2 summary per source).
    """
    from pourfeel.evaluation.reproduce import check_run_folder
    from pourfeel.evaluation.reproduce import reproduce as run

    try:
        _workers("--workers", workers)
        target = _ray_target(ray, None, None)
        check_run_folder(out, option="--out")
        res = run(out, quick=quick, world=_world(world, arm), workers=workers, progress=not as_json, ray=target)
    except PourfeelError as exc:
        _fail(exc, as_json)
    except OSError as exc:
        _fail(f"cannot write the run folder {out}: {exc.strerror or exc} (the dataset and models finished so "
              "far are kept; run again to resume)", as_json, code=EXIT_FAILED)
    paths = res.get("paths", {})
    if as_json:
        _json({k: res.get(k) for k in ("paths", "elapsed_s", "mode", "sources")})
        return
    console.print(f"[bold green]done[/]: {escape(str(paths.get('report', out / 'report.md')))}")
    if "elapsed_s" in res:
        console.print(f"elapsed {res['elapsed_s']:.0f} s")


# ------------------------------------------------------------------------------------- study
study_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Studies over many simulated robots (what is the method's, what one robot's).")
app.add_typer(study_app, name="study")


@study_app.command("robots")
def study_robots_cmd(
    robots: Annotated[int, typer.Option("--robots", help="Robots to draw (robot_seed 0 .. N-1; docs/population.md).")],
    noise_scale: Annotated[str, typer.Option("--noise-scale", help="Comma-separated factors on the torque sensors' noise, offset and drift magnitudes (a grid axis), e.g. 1,2,4.")] = "1",
    grasp_tolerance_mm: Annotated[str, typer.Option("--grasp-tolerance-mm", help="Comma-separated fixture tolerances [mm] (a grid axis; the paper: 1), e.g. 1,2,3: each sets robot.grasp_perturbation_m and scales the arm repeatability robot.grasp_repeatability_m by it / 1 mm.")] = "1",
    quick: Annotated[bool, typer.Option("--quick", help="reproduce --quick's sizes for every robot.")] = False,
    workers: Annotated[int | None, typer.Option(help="Worker processes, 1 to 4 per core (default: one per core).")] = None,
    out: Annotated[Path, typer.Option(help="Study folder (re-running it skips the finished robots).")] = Path("runs/study-robots"),
    ray: CampaignRayOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """For each robot (and grid cell): collect, train, evaluate offline and on table2, novel-locations and
    novel-grasps; then report.md, metrics.json and box plots across robots.

    With --json, prints {"paths", "wall_s", "per_robot"}.
    """
    from pourfeel.study import check_robots, check_study_folder, parse_floats
    from pourfeel.study import study_robots as run

    try:
        check_robots(robots)
        noise = parse_floats("--noise-scale", noise_scale, 0.0, 100.0, lo_open=True)
        grasp = parse_floats("--grasp-tolerance-mm", grasp_tolerance_mm, 0.0, 5.0, unit="mm")
        _workers("--workers", workers)
        target = _ray_target(ray, None, None)
        check_study_folder(out, option="--out")

        def said(row: dict) -> None:
            if not as_json:
                w = "" if row["wall_s"] is None else f" in {row['wall_s']:.0f} s"
                err.print(f"{row['cell']} robot {row['robot_seed']}: {'reused' if row['skipped'] else 'done' + w}")

        res = run(out, robots, noise, grasp, quick=quick, workers=workers, progress=not as_json, on_robot=said,
                  ray=target)
    except PourfeelError as exc:
        _fail(exc, as_json)
    except OSError as exc:
        _fail(f"cannot write the study folder {out}: {exc.strerror or exc} (finished robots are kept; run again "
              "to resume)", as_json, code=EXIT_FAILED)
    if as_json:
        _json({k: res.get(k) for k in ("paths", "wall_s", "per_robot")})
        return
    console.print(f"[bold green]done[/]: {escape(res['paths']['report'])}")
    console.print(f"elapsed {res['wall_s']:.0f} s")


# ------------------------------------------------------------------------------- real robots
def _kortex_robot(host: str, dry_run: bool = False):
    """A KortexRobot for ``host``: the wheel's absence and missing credentials are one line (exit 2)
    before anything connects. Credentials come from KORTEX_USER / KORTEX_PASSWORD or a prompt."""
    from pourfeel.robot.kortex import KortexRobot, credentials_from_env, load_kortex_api

    load_kortex_api()  # the wheel first: its absence is the one line a user needs
    creds = ("", "") if dry_run else credentials_from_env(prompt=sys.stdin.isatty())
    return KortexRobot(host, creds)


def _evaluate_on_hardware(hw, ctx, models, protocol, out, srcs, seed, w, robot: str, as_json: bool,
                          controller: Any = None, live: Any = None) -> dict:
    """``evaluate --robot --scale``: the protocol poured on the arm, one trial at a time, weighed by
    the scale; the same metrics.json, tables and figures as in simulation."""
    from pourfeel.evaluation.cli_support import _write_outputs, check_evaluate_out, plan_sources
    from pourfeel.evaluation.protocols import load_protocol
    from pourfeel.evaluation.runner import evaluate as run_eval
    from pourfeel.evaluation.tables import print_evaluation
    from pourfeel.hardware.trials import hardware_eval_runner
    from pourfeel.pour import load_models_dir
    from pourfeel.robot.session import HARDWARE_FEEDBACKS
    from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES

    check_evaluate_out(out)
    if not _given(ctx, "sources"):
        srcs = [x for x in srcs if x in HARDWARE_FEEDBACKS]
    bad = [x for x in srcs if x not in HARDWARE_FEEDBACKS]
    if bad:
        raise PourfeelError(f"feedback {bad} cannot run on the arm; valid on hardware: {list(HARDWARE_FEEDBACKS)}")
    proto = load_protocol(protocol, LOCATION_NAMES, GRASP_NAMES)
    mdl = load_models_dir(models) if models is not None else None
    srcs = plan_sources(srcs, mdl, _given(ctx, "sources"))
    factory, sc, operator = hw
    with sc:
        res = run_eval(mdl, proto, w, sources=srcs, seed=seed, progress=False, workers=1, controller=controller,
                       trial_runner=hardware_eval_runner(robot_factory=factory, scale=sc, operator=operator,
                                                         controller=controller, robot_name=robot, live=live))
    metrics = res.to_json()
    if not as_json:
        print_evaluation(res, console=console)
    if out is not None:
        _write_outputs(out, metrics, res)
    return metrics


def _hardware_rig(robot: str | None, scale: str | None, command: str):
    """``--robot kortex:HOST --scale ati:HOST`` -> (robot factory, Scale, operator prompt), or
    None for the simulated cell. Refused in one line before anything connects."""
    if robot is None and scale is None:
        return None
    if robot is None or scale is None:
        raise PourfeelError(f"{command} on hardware needs both --robot kortex:HOST and --scale ati:HOST "
                            "(the receiver is weighed by the scale)")
    from pourfeel.hardware.scale import Scale, parse_scale_spec
    from pourfeel.robot.hardware import parse_robot_spec

    spec = parse_robot_spec(robot)
    if spec.kind != "kortex":
        raise PourfeelError(f"{command} on hardware is wired for kortex:HOST; got {spec.kind}:HOST")
    sspec = parse_scale_spec(scale)
    from pourfeel.robot.kortex import KortexRobot, credentials_from_env, load_kortex_api

    load_kortex_api()  # the wheel's absence first: the one line a user needs
    if not sys.stdin.isatty():
        raise PourfeelError(f"{command} on hardware prompts an operator between trials: run it at a terminal")
    creds = credentials_from_env(prompt=True)

    def operator(msg: str) -> None:
        input(msg + " ")

    return (lambda: KortexRobot(spec.host, creds)), Scale.from_spec(sspec), operator


@contextlib.contextmanager
def _driver_output_to_stderr():
    """Send what the vendor driver's native code prints on file descriptor 1 (libfranka and
    franky write notices there) to stderr while it runs, so stdout holds only pourfeel's output
    (--json stays one JSON document)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real stdout (e.g. a test runner's capture): nothing native can reach it
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001 - restoring the descriptor matters more
            pass
        os.dup2(saved, 1)
        os.close(saved)


def _robot_pour(robot: str | None, dry_run: bool, *, world: Path | None, source_ml: float, target_ml: float | None,
                speed_mlps: float, feedback: str, models: Path | None, location: Any, grasp: str,
                open_loop: bool, plot: Path | None, as_json: bool, controller: Any = None,
                live: Any = None) -> None:
    """``pourfeel pour --robot KIND:HOST [--dry-run]``: the closed loop on a real arm (with
    ``live``, its time series streamed to Rerun)."""
    from pourfeel.pour import load_models_dir
    from pourfeel.robot.hardware import parse_robot_spec
    from pourfeel.robot.session import hardware_pour, plan_pour

    if robot is None:
        raise PourfeelError("--dry-run plans a pour on a real arm; give --robot franka:HOST with it")
    spec = parse_robot_spec(robot)
    if open_loop:
        raise _contradiction("--robot", "--open-loop", "a real arm runs the closed loop only")
    if plot is not None:
        raise _contradiction("--robot", "--plot", "a real arm's pour records no plot traces")
    if target_ml is None:
        raise PourfeelError("a pour on a real arm needs --target-ml")
    if spec.kind == "kortex":
        driver, w = _kortex_robot(spec.host, dry_run), _world(world, "gen3")
    else:
        from pourfeel.robot.franka import FrankaRobot, import_franky

        if not dry_run:
            import_franky()  # a missing extra: one line, before the plan is built
        driver, w = None, _world(world, "fr3")
    mdl = load_models_dir(models)
    if dry_run:
        plan, _ = plan_pour(w, source_ml=source_ml, target_ml=target_ml, speed_mlps=speed_mlps, feedback=feedback,
                            location=location, grasp=grasp, controller=controller)
        out = {"robot": robot, "dry_run": True, **plan.to_json()}
        if spec.kind == "kortex":
            out["driver"] = {"stale_after_s": driver.stale_after_s, "ports": {"tcp": 10000, "udp": 10001}}
        else:
            fr = FrankaRobot(spec.host)
            out["driver"] = {"dynamics_factor": fr.dynamics_factor, "hold_s": fr.hold_s,
                             "stale_after_s": fr.stale_after_s,
                             "limits": "the robot's joint velocity, acceleration and jerk limits times "
                                       "dynamics_factor (read on connection)"}
        if as_json:
            _json(out)
        else:
            console.print(out)
        return
    from pourfeel.live import maybe_open

    if live is not None:
        live.start()
    with _driver_output_to_stderr(), maybe_open(live, f"pour on {robot} ({feedback})") as view:
        res = hardware_pour(driver if driver is not None else FrankaRobot(spec.host), w, source_ml=source_ml,
                            target_ml=target_ml,
                            speed_mlps=speed_mlps, feedback=feedback, models=mdl, location=location, grasp=grasp,
                            controller=controller, robot_name=robot, view=view)
        if view is not None:
            view.end(res.to_json())
    out = res.to_json()
    warnings = sorted(getattr(driver, "warnings", ()) or ())
    if warnings:  # the arm's warning banks: not a stop, but the user must see them
        out["warnings"] = warnings
        out["detail"] = (out.get("detail") or "") + "; arm warnings: " + ", ".join(warnings)
    if as_json:
        _json(out)
    else:
        _print_pour(out)
    if res.outcome in ("driver_error", "robot_fault", "robot_state_stale", "robot_state_nan", "interrupted",
                       "refused"):
        raise typer.Exit(EXIT_FAILED)


serve_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Serve the simulated cell behind a real robot's network protocol.")
app.add_typer(serve_app, name="serve")

ft_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                     help="Read a real force/torque sensor (ATI NetF/T or Ethernet Axia over RDT).")
app.add_typer(ft_app, name="ft")


@ft_app.command("read")
def ft_read_cmd(
    ati: Annotated[str, typer.Option("--ati", help="The sensor's address (host name or IP).")],
    port: Annotated[int, typer.Option(help="RDT UDP port.")] = 49152,
    counts_per_force: Annotated[float | None, typer.Option(help="Counts per N (default: read from the sensor over TCP 49151).")] = None,
    counts_per_torque: Annotated[float | None, typer.Option(help="Counts per N m (with --counts-per-force).")] = None,
    seconds: Annotated[float, typer.Option(help="How long to read [s].")] = 2.0,
    fz_sign: Annotated[float, typer.Option(help="+1: Fz as the sensor reports it; -1: flipped (load positive).")] = 1.0,
    as_json: JsonOpt = False,
) -> None:
    """Read the sensor for --seconds: sample rate, packets lost, mean and std of Fz [N] and [ml].

    JSON keys: rate_hz, packets_lost, fz_mean_n, fz_std_n, fz_mean_ml (and samples, reordered,
    duplicates, calibration: "sensor" or "given").
    """
    from pourfeel.hardware.ati import Calibration, read_fz

    try:
        if (counts_per_force is None) != (counts_per_torque is None):
            raise PourfeelError("give both --counts-per-force and --counts-per-torque, or neither (then the "
                                "calibration is read from the sensor)")
        if not (0 < port < 65536):
            raise PourfeelError(f"--port {port} is out of range; valid: 1 .. 65535 (RDT uses 49152)")
        cal = None if counts_per_force is None else Calibration(counts_per_force, counts_per_torque)
        if fz_sign not in (1.0, -1.0):
            raise PourfeelError(f"--fz-sign {fz_sign:g} is not valid; valid: 1 or -1")
        if not (math.isfinite(seconds) and 0.0 < seconds <= 3600.0):
            raise PourfeelError(f"--seconds {seconds:g} is out of range; valid: (0, 3600]")
    except PourfeelError as exc:
        _fail(exc, as_json)
    try:
        r = read_fz(ati, port, seconds=seconds, calibration=cal, fz_sign=fz_sign)
    except PourfeelError as exc:  # the sensor did not answer, or reported an error: a failed read
        _fail(exc, as_json, code=EXIT_FAILED)
    if as_json:
        _json(r.to_json())
        return
    console.print(f"{ati}:{port}  {r.rate_hz:.1f} Hz, {r.packets_lost} packets lost "
                  f"({r.samples} samples, calibration from the {r.calibration})", markup=False)
    console.print(f"Fz mean {r.fz_mean_n:+.4f} N ({r.fz_mean_ml:+.1f} ml), std {r.fz_std_n:.4f} N", markup=False)


@serve_app.command("franka")
def serve_franka_cmd(
    world: WorldOpt = None,
    truth_out: Annotated[Path | None, typer.Option(help="On SIGINT/SIGTERM, write the world's truth (received_ml, spilled_ml, remaining_ml) to this JSON file.")] = None,
    source_ml: Annotated[float, typer.Option(help="Water in the source container [ml].")] = 220.0,
    location: Annotated[str, typer.Option(help="Named receiver location: trained | novel_left | novel_right.")] = "trained",
    grasp: Annotated[str, typer.Option(help="Named grasp: trained | novel_high | novel_low.")] = "trained",
    seed: Annotated[int, typer.Option(help="Seed of the world's sensor noise and grasp perturbation (as pour --seed).")] = 0,
    realtime: Annotated[float, typer.Option(help="Pacing: 1 = real time (1 kHz), 0 = as fast as this machine steps, 0 .. 10.")] = 1.0,
) -> None:
    """Serve pourfeel's FR3 cell (cup, liquid, receiver on its plate) as a Franka robot on loopback
    (libfranka's protocol, franky-sim's server): any libfranka client drives the cup and the water.

    Prints the address it serves; stops on SIGINT or SIGTERM and then writes --truth-out.

    \b
    Example:
      pourfeel serve franka --truth-out truth.json &
      pourfeel pour --robot franka:127.0.0.1 --feedback analytical-fz --target-ml 120
    """
    from pourfeel.serve import ServeOptions, serve_franka

    try:
        if truth_out is not None and truth_out.suffix != ".json":
            raise PourfeelError(f"--truth-out {truth_out}: give a .json file")
        opts = ServeOptions(source_ml=source_ml, location=location, grasp=grasp, seed=seed, realtime=realtime)
        w = _world(world, "fr3")
        truth = serve_franka(w, opts, truth_out, announce=lambda m: (print(m, flush=True)))
    except PourfeelError as exc:
        _fail(exc)
    print(json.dumps(truth), flush=True)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
