"""The paper's performance indices and its figures, from a run's columnar data.

Indices (Section 3, Table 2), over the evaluation window, in metres:

- ``max_abs_error`` = M_e = max |e|
- ``mean_abs_error`` = mu_e = mean |e|
- ``std_error`` = std(e), the standard deviation of the signed error
- ``std_abs_error`` = std(|e|)

The paper calls its third index sigma_e, "standard deviation of tracking error", yet every sigma_e it
prints is below its mu_e. For an error that swings about zero, std(e) >= mean|e| (std(e)^2 =
mean(e^2) >= mean(|e|)^2 when the mean of e is ~0), so its sigma_e must be std(|e|). Both are
reported, named so.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from hsa_rig.host.extras import require_plotting

INDEX_KEYS = ("max_abs_error", "mean_abs_error", "std_error", "std_abs_error")


def compute_indices(e: np.ndarray) -> dict[str, float]:
    """M_e, mu_e, std(e), std(|e|) of the error samples ``e`` (metres). NaNs are refused."""
    e = np.asarray(e, dtype=float)
    if e.size == 0:
        raise ValueError("no samples to evaluate")
    if not np.all(np.isfinite(e)):
        raise ValueError(f"{int(np.sum(~np.isfinite(e)))} non-finite error samples")
    a = np.abs(e)
    return {
        "max_abs_error": float(a.max()),
        "mean_abs_error": float(a.mean()),
        "std_error": float(e.std()),
        "std_abs_error": float(a.std()),
    }


def evaluation_mask(data: Mapping[str, np.ndarray], skip: float = 0.0) -> np.ndarray:
    """Samples that count: RUNNING (state 2), from ``skip`` seconds after the first RUNNING sample,
    with a measured error (``e`` is NaN where the cycle's A/D sample was lost or invalid).

    ``skip`` is the trajectory's fade-in: the indices judge tracking of the reference, not the
    blend from the hold position into it.
    """
    state = np.asarray(data["state"])
    t = np.asarray(data["t"], dtype=float)
    run = state == 2
    if not run.any():
        return run
    t0 = t[run][0]
    return run & (t >= t0 + skip - 1e-9) & np.isfinite(np.asarray(data["e"], dtype=float))


def indices_of_run(data: Mapping[str, np.ndarray], skip: float = 0.0) -> dict[str, float]:
    m = evaluation_mask(data, skip)
    if not m.any():
        raise ValueError("the run has no RUNNING samples to evaluate")
    return compute_indices(np.asarray(data["e"], dtype=float)[m])


def format_table(rows: list[Mapping], with_paper: bool = True) -> str:
    """A fixed-width table in mm of index rows (``sim --json`` row shape)."""
    head = f"{'rig':<7} {'reference':<16} {'controller':<8} {'Me':>8} {'mu_e':>8} {'std(e)':>8} {'std|e|':>8}"
    if with_paper:
        head += f" | {'paper Me':>8} {'mu_e':>7} {'sigma_e':>7}"
    lines = [head + "   [mm]", "-" * len(head)]
    for r in rows:
        s = (f"{r['rig']:<7} {r['reference']:<16} {r['controller']:<8} "
             + " ".join(f"{r[k] * 1e3:8.3f}" for k in INDEX_KEYS))
        if with_paper:
            p = r.get("paper")
            s += " | " + (" ".join(f"{v * 1e3:{w}.3f}" for v, w in zip(p, (8, 7, 7), strict=True))
                          if p else f"{'-':>8} {'-':>7} {'-':>7}")
        lines.append(s)
    return "\n".join(lines)


def plot_run(data: Mapping[str, np.ndarray], out_dir: str | Path, title: str,
             prefix: str = "run") -> list[Path]:
    """Write the paper's figures for one run as PNG: tracking (Figs. 2, 6), error (3, 7), control
    input (4), ESO estimates vs truth (5). Returns the files written. Positions in mm.
    Needs the ``host`` extra (matplotlib; host/extras.py)."""
    require_plotting()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(data["t"], dtype=float)
    t = t - t[0]
    files: list[Path] = []

    def save(fig, name: str) -> None:
        p = out / f"{prefix}-{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, np.asarray(data["x_d"]) * 1e3, "k--", lw=1, label="x_d")
    ax.plot(t, np.asarray(data["y"]) * 1e3, lw=1, label="y")
    ax.set(xlabel="t [s]", ylabel="position [mm]", title=f"{title}: position tracking")
    ax.legend(loc="upper right")
    save(fig, "tracking")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, np.asarray(data["e"]) * 1e3, lw=1)
    ax.set(xlabel="t [s]", ylabel="e = x_d - y [mm]", title=f"{title}: tracking error")
    save(fig, "error")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, np.asarray(data["u"]), lw=1)
    ax.set(xlabel="t [s]", ylabel="u [V]", title=f"{title}: control input")
    save(fig, "control")

    x4 = np.asarray(data.get("x4_hat", np.full_like(t, math.nan)), dtype=float)
    if np.isfinite(x4).any():
        fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        pairs = [("x2_hat", "v_true", "velocity [m/s]"), ("x3_hat", "a_true", "acceleration [m/s^2]"),
                 ("x4_hat", "d_true", "lumped disturbance x4 [m/s^3]")]
        for ax, (est, tru, lab) in zip(axs, pairs, strict=True):
            if tru in data and np.isfinite(np.asarray(data[tru], dtype=float)).any():
                ax.plot(t, np.asarray(data[tru]), "k", lw=1, label="truth")
            ax.plot(t, np.asarray(data[est]), lw=1, alpha=0.8, label="ESO")
            ax.set_ylabel(lab)
            ax.legend(loc="upper right")
        axs[0].set_title(f"{title}: ESO estimates")
        axs[-1].set_xlabel("t [s]")
        save(fig, "eso")
    return files


def plot_comparison(runs: Mapping[str, Mapping[str, np.ndarray]], out_dir: str | Path, title: str,
                    prefix: str) -> list[Path]:
    """Overlay several controllers on one reference (the paper's Figs. 2-4, 6-7 style). Needs the
    ``host`` extra (matplotlib; host/extras.py)."""
    require_plotting()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for key, lab, scale, name in (("y", "position [mm]", 1e3, "tracking"), ("e", "e [mm]", 1e3, "error"),
                                  ("u", "u [V]", 1.0, "control")):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        first = True
        for ctrl, d in runs.items():
            t = np.asarray(d["t"]) - d["t"][0]
            if key == "y" and first:
                ax.plot(t, np.asarray(d["x_d"]) * scale, "k--", lw=1, label="x_d")
            ax.plot(t, np.asarray(d[key]) * scale, lw=1, label=ctrl)
            first = False
        ax.set(xlabel="t [s]", ylabel=lab, title=f"{title}: {name}")
        ax.legend(loc="upper right")
        fig.tight_layout()
        p = out / f"{prefix}-{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
    return files
