"""The result of a simulation: labelled arrays, metrics, files and figures.

Every array is sampled at the output rate on the *true* state. Shapes: T output
samples, N robots, F followers (in the order of ``formation.followers``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from visform.camera import desired_position, visible
from visform.files import atomic_write, json_dumps_strict
from visform.formation import Formation
from visform.geometry import Array


def settling_time(t: Array, err: Array, threshold: float) -> float | None:
    """Earliest sample time after which ``err`` stays at or below ``threshold`` (None if never)."""
    above = np.flatnonzero(~(err <= threshold))
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(t) - 1:
        return None
    return float(t[above[-1] + 1])


@dataclass
class SimulationResult:
    """Arrays of one run and what is measured on them."""

    name: str
    formation: Formation
    t: Array  # (T,)
    poses: Array  # (T, N, 3)
    rel: Array  # (T, F, 3) leader pose in follower frame
    s: Array  # (T, F, 2) true normalized feature
    e: Array  # (T, F, 2) image error (15)
    lower: Array  # (T, F, 2) funnel bounds (16)
    upper: Array
    lam_hat: Array  # (T, F)
    v: Array  # (T, N)
    omega: Array  # (T, N)
    clamped: Array  # (T, F) bool: the law saw xi outside its funnel
    info: dict = field(default_factory=dict)
    paper_lower: Array | None = None  # (T, F, 2) the paper's funnel (17)-(19) where the law uses another
    paper_upper: Array | None = None
    counters: dict = field(default_factory=dict)  # per-follower frame counts of a sampled run, (F,) each
    laws: tuple[str, ...] = ()  # the law of each follower
    # sampled runs: what the controller was given and did, at the output times (None in continuous runs)
    z: Array | None = None  # (T, F, 2) the measured normalized feature of the last frame (NaN: lost)
    valid: Array | None = None  # (T, F) bool: that measurement was used
    cmd_raw: Array | None = None  # (T, F, 2) the law's command before the limits
    loop: np.ndarray | None = None  # (F,) the controller records (visform.control.records.PARAMS) of the run

    # ---- derived signals -------------------------------------------------
    def pixel_error(self) -> Array:
        """``sqrt((fx e_p)^2 + (fy e_q)^2)`` per sample and follower, (T, F)."""
        return np.linalg.norm(self.e * self.formation.camera.focal, axis=-1)

    def desired_positions(self) -> Array:
        """Desired leader position in each follower frame (F, 2), from s* and the true h."""
        return desired_position(self.formation.params.s_star, self.formation.height)

    def formation_error(self) -> Array:
        """``||r_lf - r_lf^d||`` per sample and pair (T, F), as Fig. 5(b)."""
        return np.linalg.norm(self.rel[..., :2] - self.desired_positions(), axis=-1)

    def visible(self) -> Array:
        """True where the ball is in front of the camera and inside the image (T, F)."""
        return visible(self.rel, self.s, self.formation.camera.fov())

    # ---- metrics ---------------------------------------------------------
    def metrics(self) -> dict:
        """The numbers of metrics.json (see README, 'Metrics'), by :func:`visform.sim.metrics.accumulate_k`."""
        # here: visform.sim's package imports this module (through sim.continuous), and its kernels load with it
        from visform.sim.metrics import ACC, Series, accumulate_series_k, follower_rows, tail_mask

        fm = self.formation
        prm = np.asarray(self.loop if self.loop is not None else fm.params)
        cam = fm.camera
        acc = np.zeros(len(fm.followers), ACC)
        with np.errstate(all="ignore"):
            series = Series(self.t, self.rel, self.v[:, fm.followers], self.omega[:, fm.followers], self.clamped,
                            self.lam_hat, tail_mask(self.t))
            accumulate_series_k(acc, prm, np.asarray(fm.height, float), series, cam.fx, cam.fy,
                                np.ascontiguousarray(cam.fov()))
        laws = list(self.laws) if self.laws else ["paper"] * len(fm.followers)
        rows = follower_rows(acc, self.t, fm.follower_names, [fm.names[i] for i in fm.leaders_of_followers], laws,
                             1.0 / np.asarray(fm.height, float), self.counters or None)
        return {
            "scenario": self.name,
            "duration": float(self.t[-1]),
            "samples": int(len(self.t)),
            "sim": dict(self.info),
            "followers": rows,
        }

    # ---- files -----------------------------------------------------------
    def timeseries_columns(self) -> tuple[list[str], Array]:
        """Column names and a (T, C) table: time, every robot's pose and command, every follower's signals."""
        fm = self.formation
        names, cols = ["t"], [self.t]
        for i, r in enumerate(fm.names):
            for k, lab in enumerate(("x", "y", "theta")):
                names.append(f"{r}.{lab}")
                cols.append(self.poses[:, i, k])
            names += [f"{r}.v", f"{r}.omega"]
            cols += [self.v[:, i], self.omega[:, i]]
        for j, r in enumerate(fm.follower_names):
            for k, c in enumerate("pq"):
                names += [f"{r}.e_{c}", f"{r}.lower_{c}", f"{r}.upper_{c}"]
                cols += [self.e[:, j, k], self.lower[:, j, k], self.upper[:, j, k]]
            names += [f"{r}.lambda_hat", f"{r}.formation_error"]
            cols += [self.lam_hat[:, j], self.formation_error()[:, j]]
            if self.z is not None:
                assert self.valid is not None and self.cmd_raw is not None  # a sampled run records the three
                pix = self.z[:, j] * fm.camera.focal + np.array([fm.camera.cx, fm.camera.cy])
                names += [f"{r}.measured_m", f"{r}.measured_n", f"{r}.valid", f"{r}.v_raw", f"{r}.omega_raw"]
                cols += [pix[:, 0], pix[:, 1], self.valid[:, j].astype(float), self.cmd_raw[:, j, 0],
                         self.cmd_raw[:, j, 1]]
        return names, np.stack(cols, axis=1)

    def to_csv(self) -> str:
        names, table = self.timeseries_columns()
        buf = io.StringIO()
        np.savetxt(buf, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g")
        return buf.getvalue()

    def to_pandas(self):
        """The time series as a pandas DataFrame (pandas must be installed)."""
        try:
            import pandas as pd  # pyright: ignore[reportMissingImports]
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError("to_pandas needs pandas: pip install pandas") from exc
        names, table = self.timeseries_columns()
        return pd.DataFrame(table, columns=names)

    def save(self, out_dir: Path, *, resolved_toml: str | None = None, figures: bool = True) -> dict[str, Path]:
        """Write metrics.json, timeseries.csv, scenario.resolved.toml and the figures into ``out_dir``.

        Each file is written atomically; metrics.json, the summary, is written last.
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        files: dict[str, Path] = {}
        if resolved_toml is not None:
            files["scenario"] = out_dir / "scenario.resolved.toml"
            atomic_write(files["scenario"], resolved_toml)
        files["timeseries"] = out_dir / "timeseries.csv"
        atomic_write(files["timeseries"], self.to_csv())
        if figures:
            files.update(self.plot(out_dir))
        files["metrics"] = out_dir / "metrics.json"
        atomic_write(files["metrics"], json_dumps_strict(self.metrics(), indent=2) + "\n")
        return files

    # ---- figures ---------------------------------------------------------
    def plot(self, out_dir: Path) -> dict[str, Path]:
        """PNG figures mirroring Fig. 5 of the paper; returns their paths by name."""
        from visform import figures  # matplotlib, where a figure is drawn

        return figures.save_all(self, Path(out_dir))
