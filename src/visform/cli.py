"""The ``visform`` command line (Typer). The only module that prints."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from visform import scenario as scn

app = typer.Typer(
    help="visform: vision-only leader-follower formation control with a prescribed-performance funnel.\n\n"
    "Scenario files (TOML) describe the robots, the camera and the controller; see scenarios/ and README.md.",
    no_args_is_help=True,
    add_completion=False,
)
out = Console(soft_wrap=True)
err = Console(stderr=True)


def _load(path: Path, **overrides) -> scn.Scenario:
    try:
        s = scn.load(path)
        return s.with_overrides(**overrides) if overrides else s
    except scn.ScenarioError as exc:
        err.print(f"[red]error[/red] in {path}: {exc}", soft_wrap=True, highlight=False)
        raise typer.Exit(2) from None


@app.command()
def run(
    scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
    out_dir: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output folder (default runs/NAME).")] = None,
    transform: Annotated[
        Optional[str], typer.Option(help="Override [controller] transform for every follower: paper or centered.")
    ] = None,
    figures: Annotated[bool, typer.Option(help="Write the PNG figures.")] = True,
) -> None:
    """Simulate a scenario; write metrics.json, timeseries.csv, scenario.resolved.toml and figures into --out."""
    from visform.sim import simulate

    s = _load(scenario, **({"transform": transform} if transform else {}))
    out_dir = out_dir or Path("runs") / s.name
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[t]}"),
                  TimeElapsedColumn(), console=err, transient=True) as bar:
        task = bar.add_task(f"simulating {s.name}", total=1.0, t="")
        res = simulate(s, progress=lambda f: bar.update(task, completed=f, t=f"t = {f * s.spec.duration:6.2f} s"))
        bar.update(task, description="writing files", completed=1.0)
        files = res.save(out_dir, resolved_toml=s.resolved_toml(), figures=figures)
    m = res.metrics()
    out.print(f"[bold]{s.name}[/bold]: {m['duration']:g} s simulated in {res.info['wall_s']:.2f} s "
              f"({res.info['method']}, {res.info['nfev']} right-hand-side calls)")
    for name, fm in m["followers"].items():
        st = fm["settling_time_s"]
        out.print(f"  {name} (leader {fm['leader']}): max funnel ratio {fm['max_funnel_ratio']:.3f}, "
                  f"steady-state error {fm['steady_state_error_px']:.2f} px, "
                  f"settling {'never' if st is None else f'{st:.2f} s'}, "
                  f"FOV {'VIOLATED' if fm['fov_violated'] else 'kept'}")
    out.print(f"wrote {out_dir}/")
    for name, p in files.items():
        out.print(f"  {p}")


@app.command()
def check(scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")]) -> None:
    """Validate a scenario file and print it with every default filled in."""
    s = _load(scenario)
    out.print(s.resolved_toml(), highlight=False, markup=False)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
