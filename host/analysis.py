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


def window_indices(data: Mapping[str, np.ndarray], width: float, skip: float = 0.0) -> list[dict[str, float]]:
    """M_e and mu_e per window of ``width`` s over the evaluation window (:func:`evaluation_mask`):
    windows [t0 + i width, t0 + (i + 1) width), t0 the first evaluated sample; the last may be
    shorter. ``t0``/``t1`` in s from the trajectory's start (first RUNNING sample)."""
    if not (math.isfinite(width) and width > 0.0):
        raise ValueError(f"window width must be finite and > 0 s, got {width!r}")
    m = evaluation_mask(data, skip)
    if not m.any():
        return []
    t = np.asarray(data["t"], dtype=float)
    start = t[np.asarray(data["state"]) == 2][0]
    e = np.abs(np.asarray(data["e"], dtype=float))
    tm, em = t[m], e[m]
    first = tm[0]
    k = np.floor((tm - first) / width + 1e-9).astype(int)
    out = []
    for i in range(int(k.max()) + 1):
        sel = k == i
        if sel.any():
            out.append({"t0": float(first + i * width - start), "t1": float(min(first + (i + 1) * width,
                                                                                tm[-1]) - start),
                        "max_abs_error": float(em[sel].max()), "mean_abs_error": float(em[sel].mean())})
    return out


REST_SETTLE_S = 0.1  # s skipped at the start of a hold at rest (the observer's reset transient)
REST_U_RMS = 0.05  # V: command ripple at rest, the goal of issue 11 point 3
REST_Y_PP = 20e-6  # m: position ripple at rest (peak to peak), same goal


def rest_ripple(data: Mapping[str, np.ndarray], dt: float) -> list[dict[str, float | str]]:
    """Ripple in every hold at rest of a run: each ARMED stretch (state 1) whose reference is constant
    (after arm; after the landing: from where x_d stops moving), less its first REST_SETTLE_S.

    Per hold: ``u_rms`` = rms of u about its mean (V), ``u_step_rms`` = rms of the step-to-step change
    of u (V), ``y_pp`` = peak to peak of the true position where the run has one (``y_true``, a
    simulation), else of the measured y (m), ``y_meas_pp`` of the measured y (sensor noise included),
    ``ok`` = u_rms < REST_U_RMS and y_pp < REST_Y_PP."""
    state = np.asarray(data["state"])
    armed = state == 1
    xd = np.asarray(data["x_d"], dtype=float)
    u = np.asarray(data["u"], dtype=float)
    y = np.asarray(data["y"], dtype=float)
    yt = np.asarray(data["y_true"], dtype=float) if "y_true" in data else None
    t = np.asarray(data["t"], dtype=float)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], armed.astype(int), [0]])))
    out: list[dict[str, float | str]] = []
    ran = False
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if a > 0 and (state[:a] == 2).any():
            ran = True
        seg = xd[a:b]
        moving = np.flatnonzero(seg != seg[-1])
        a0 = a + (int(moving[-1]) + 1 if moving.size else 0) + round(REST_SETTLE_S / dt)
        if b - a0 < 10:
            continue
        sl = slice(a0, b)
        uu = u[sl]
        pos = yt[sl] if yt is not None and np.isfinite(yt[sl]).all() else y[sl]
        ym = y[sl][np.isfinite(y[sl])]
        u_rms = float(np.std(uu))
        y_pp = float(np.ptp(pos))
        out.append({"hold": "landing" if ran else "arm", "t0": float(t[a0]), "t1": float(t[b - 1]),
                    "u_rms": u_rms, "u_step_rms": float(np.sqrt(np.mean(np.diff(uu) ** 2))),
                    "y_pp": y_pp, "y_meas_pp": float(np.ptp(ym)) if ym.size else math.nan,
                    "ok": bool(u_rms < REST_U_RMS and y_pp < REST_Y_PP)})
    return out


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


def format_dist_table(rows: list[Mapping], seeds: list[int] | None = None) -> str:
    """Rows over seeds (host/offline.py ``aggregate``): each index as median [min-max] in mm; with rest
    ripple (``--rest``) the worst hold's command rms (V) and position peak to peak (um) likewise."""
    rest = any("rest_u_rms" in r for r in rows)
    head = (f"{'rig':<7} {'reference':<16} {'controller':<8} {'Me [mm]':>22} {'mu_e [mm]':>22} "
            f"{'std|e| [mm]':>22}")
    if rest:
        head += f" {'rest u [V rms]':>22} {'rest y [um p-p]':>19}"
    lines = [head + (f"   median [min-max] over {len(seeds)} seeds" if seeds else ""), "-" * len(head)]

    def cell(r, k, scale, fmt, width):
        txt = f"{r[k] * scale:{fmt}} [{r['min'][k] * scale:{fmt}}-{r['max'][k] * scale:{fmt}}]"
        return f"{txt:>{width}}"

    for r in rows:
        s = (f"{r['rig']:<7} {r['reference']:<16} {r['controller']:<8} "
             + " ".join(cell(r, k, 1e3, ".3f", 22)
                        for k in ("max_abs_error", "mean_abs_error", "std_abs_error")))
        if rest:
            s += " " + cell(r, "rest_u_rms", 1.0, ".3f", 22) + " " + cell(r, "rest_y_pp", 1e6, ".0f", 19)
        if r.get("faulted_seeds"):
            s += f"  FAULT on seeds {r['faulted_seeds']}"
        lines.append(s)
    return "\n".join(lines)


# --- figures ---------------------------------------------------------------------------------------
#
# One look for every run, whichever command made it (``sim --plot``, ``run --plot``, ``analyze
# --plot``): the same file names and titles (:func:`plot_names`), time from the trajectory's start,
# the fade-in and the evaluation window shaded, the indices written beside the error, legends
# outside the axes, SI units with a prefix a person reads (mm, MPa, V, km/s^3).

FIGURES = ("run", "tracking", "error", "control", "eso", "pressure")  # file name suffixes
_FADE_COLOUR = "#f4a259"
_EVAL_COLOUR = "#8cc084"
_Y_COLOUR = "#1f77b4"
_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
_PREFIXES = ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "\u00b5"))


def plot_names(rig: str | None, reference: str | None, controller: str | None) -> tuple[str, str]:
    """(file prefix, title) of a run's figures: ``bench-paper-sine-astsmc`` and
    ``astsmc on paper-sine, rig bench``, the same from ``sim``, ``run`` and ``analyze``."""
    parts = [str(v) if v else "unknown" for v in (rig, reference, controller)]
    prefix = "-".join("".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in p) for p in parts)
    return prefix, f"{parts[2]} on {parts[1]}, rig {parts[0]}"


def si_prefix(values: np.ndarray, unit: str, prefixable: bool = True) -> tuple[float, str]:
    """(factor, unit) so that ``values * factor`` has its largest magnitude in [1, 1000):
    3e5 m/s³ -> (1e-3, "km/s³"). A unit a prefix cannot go on (m^½/s²: "k" would read as (km)^½)
    gets a power of ten instead: (1e-3, "10³ m^½/s²"). All NaN or all zero: (1, unit)."""
    v = np.asarray(values, dtype=float)
    v = np.abs(v[np.isfinite(v)])
    peak = float(v.max()) if v.size else 0.0
    if peak == 0.0:
        return 1.0, unit
    scale, p = next(((s, p) for s, p in _PREFIXES if peak >= s), _PREFIXES[-1])
    if scale == 1.0:
        return 1.0, unit
    if prefixable:
        return 1.0 / scale, p + unit
    exp = round(math.log10(scale))
    return 1.0 / scale, "10" + str(exp).translate(_SUPERSCRIPT) + " " + unit


class _Run:
    """The signals and windows of one run, prepared once for every panel."""

    def __init__(self, data: Mapping[str, np.ndarray], skip: float, fault: str | None = None) -> None:
        self.fault = fault
        self.d = {k: np.asarray(v, dtype=float) for k, v in data.items()}
        t = self.d["t"]
        state = self.d["state"]
        running = np.nonzero(state == 2)[0]
        self.t0 = float(t[running[0]]) if running.size else float(t[0])
        # a recording with no RUNNING sample (a hold) is plotted from its first sample
        self.xlabel = "t [s] from the trajectory's start" if running.size else \
            "t [s] from the recording's start (no RUNNING sample: no evaluation window)"
        self.t = t - self.t0
        self.skip = float(skip)
        self.fade = (0.0, self.skip) if running.size and self.skip > 0 else None
        m = evaluation_mask(data, skip) if running.size else np.zeros(t.size, dtype=bool)
        self.window = (float(self.t[m][0]), float(self.t[m][-1])) if m.any() else None
        self.indices = compute_indices(self.d["e"][m]) if m.any() else None
        faulted = np.nonzero(state == 3)[0]
        self.fault_t = float(self.t[faulted[0]]) if faulted.size else None

    def has(self, name: str) -> bool:
        return name in self.d and bool(np.isfinite(self.d[name]).any())

    def shade(self, ax, label: bool = True) -> None:
        if self.fade is not None:
            ax.axvspan(*self.fade, color=_FADE_COLOUR, alpha=0.18, lw=0, zorder=0,
                       label=f"fade-in ({self.skip * 1e3:.0f} ms)" if label else None)
        if self.window is not None:
            ax.axvspan(*self.window, color=_EVAL_COLOUR, alpha=0.10, lw=0, zorder=0,
                       label="evaluation window" if label else None)
        if self.fault_t is not None:
            ax.axvline(self.fault_t, color="#d62728", lw=1.2, zorder=5,
                       label=f"FAULT {self.fault or ''}".strip() if label else None)


def _legend(ax) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False, fontsize=8)


def _panel_tracking(ax, r: _Run) -> None:
    r.shade(ax)
    ax.plot(r.t, r.d["y"] * 1e3, color=_Y_COLOUR, lw=2.0, label="y (measured)", zorder=2)
    ax.plot(r.t, r.d["x_d"] * 1e3, color="k", ls="--", lw=0.9, label="x_d (reference)", zorder=3)
    ax.set_ylabel("position [mm]")
    _legend(ax)


def _zoom(ax, az, r: _Run) -> None:
    """``az``: x_d and y at a reversal of the reference (where the paper sees the error chatter),
    the one with the largest |e|, scaled so that |e| there is a sixth of the height: the full view
    cannot show a 0.1 mm error on an 80 mm stroke, nor can a zoom where the reference is steep (a
    fraction of a sample's travel)."""
    lo, hi = r.window
    e, xd, y = r.d["e"], r.d["x_d"], r.d["y"]
    m = (r.t >= lo) & (r.t <= hi) & np.isfinite(e)
    v = np.abs(np.gradient(np.where(np.isfinite(xd), xd, 0.0), r.t))
    slow = m & (v <= 0.1 * float(v[m].max()))
    m_k = slow if slow.any() else m
    k = int(np.flatnonzero(m_k)[np.argmax(np.abs(e[m_k]))])
    me = abs(float(e[k]))
    band = 3.0 * max(me, 1e-6)
    a = b = k
    cap = max(5, int(0.05 * m.sum()))
    while a > 0 and k - a < cap and m[a - 1] and abs(xd[a - 1] - xd[k]) < band:
        a -= 1
    while b < len(xd) - 1 and b - k < cap and m[b + 1] and abs(xd[b + 1] - xd[k]) < band:
        b += 1
    a, b = min(a, k - 5), max(b, k + 5)
    sel = slice(max(0, a), min(len(xd), b + 1))
    tz = (r.t[sel] - r.t[k]) * 1e3
    az.plot(tz, y[sel] * 1e3, color=_Y_COLOUR, lw=2.0, zorder=2)
    az.plot(tz, xd[sel] * 1e3, color="k", ls="--", lw=0.9, zorder=3)
    az.annotate("", xy=(0.0, y[k] * 1e3), xytext=(0.0, xd[k] * 1e3),
                arrowprops={"arrowstyle": "<->", "lw": 1.0, "color": "#9467bd", "shrinkA": 0, "shrinkB": 0})
    c = 0.5 * (xd[k] + y[k]) * 1e3
    az.set_ylim(c - band * 1e3, c + band * 1e3)
    az.set_title(f"zoom at a reversal: |e| = {me * 1e3:.3f} mm", fontsize=9)
    az.set_xlabel(f"t - {r.t[k]:.3f} s [ms]")
    az.set_ylabel("position [mm]")
    az.grid(True, lw=0.3, alpha=0.6)
    ax.axvline(r.t[k], color="#9467bd", ls=":", lw=1.0, zorder=4)


def _panel_error(ax, r: _Run) -> None:
    r.shade(ax, label=False)
    ax.plot(r.t, r.d["e"] * 1e3, color="#9467bd", lw=0.8, label="e = x_d - y", zorder=2)
    ix = r.indices
    if ix is not None:
        me = ix["max_abs_error"] * 1e3
        ax.hlines([me, -me], *r.window, colors="k", linestyles=":", lw=0.8, label="\u00b1M_e", zorder=3)
        ax.text(1.01, 0.0, "over the window:\n"
                f"M_e  = {me:.3f} mm\n"
                f"\u03bc_e  = {ix['mean_abs_error'] * 1e3:.3f} mm\n"
                f"\u03c3_e  = {ix['std_abs_error'] * 1e3:.3f} mm\n"
                f"      (std |e|)\n"
                f"std e = {ix['std_error'] * 1e3:.3f} mm",
                transform=ax.transAxes, va="bottom", ha="left", fontsize=8, family="monospace")
    ax.set_ylabel("e [mm]")
    _legend(ax)


def _panel_control(ax, r: _Run) -> None:
    r.shade(ax, label=False)
    ax.plot(r.t, r.d["u"], color="#2ca02c", lw=0.8, label="u (valve)", zorder=2)
    ax.set_ylabel("u [V]")
    _legend(ax)


def _panel_signal(ax, r: _Run, est: str, true: str | None, what: str, unit: str) -> None:
    """An ESO estimate (and the simulated truth, when there is one) in one prefixed unit. The axis
    spans the estimate and the truth's 99.8th percentile: the plant's few single-sample spikes (the
    friction step at a velocity reversal) would otherwise flatten the estimate; the legend then says
    how far they reach."""
    r.shade(ax, label=False)
    e = np.abs(r.d[est][np.isfinite(r.d[est])])
    span = float(e.max()) if e.size else 0.0
    label = f"x{what} (plant truth)"
    a = np.abs(r.d[true][np.isfinite(r.d[true])]) if true and r.has(true) else None
    if a is not None and a.size:
        span = max(span, float(np.percentile(a, 99.8)))
    # the prefix of what the axis spans, not of a clipped spike
    k, u = si_prefix(np.array([span]) if span > 0 else r.d[est], unit)
    if a is not None:
        if a.max() > 1.15 * span > 0:
            label = f"x{what} (truth; clipped, |max| {a.max() * k:.3g} {u})"
        ax.plot(r.t, r.d[true] * k, color="k", lw=0.8, label=label, zorder=2)
    ax.plot(r.t, r.d[est] * k, color="#ff7f0e", lw=0.9, alpha=0.9, label=f"x\u0302{what} (ESO)", zorder=3)
    if span > 0:
        ax.set_ylim(-1.15 * span * k, 1.15 * span * k)
    ax.set_ylabel(f"x\u0302{what} [{u}]")
    _legend(ax)


def _panel_alpha(ax, r: _Run) -> None:
    r.shade(ax, label=False)
    k, u = si_prefix(r.d["alpha"], "\u221am/s\u00b2", prefixable=False)
    ax.plot(r.t, r.d["alpha"] * k, color="#8c564b", lw=1.0, label="\u03b1 (adaptive gain)", zorder=2)
    ax.set_ylabel(f"\u03b1 [{u}]")
    _legend(ax)


def _panel_pressure(ax, r: _Run) -> None:
    r.shade(ax, label=False)
    for name, colour in (("p_s", "#7f7f7f"), ("p_L", "#17becf")):
        if r.has(name):
            ax.plot(r.t, r.d[name] * 1e-6, color=colour, lw=0.8, label=name, zorder=2)
    ax.set_ylabel("pressure [MPa]")
    _legend(ax)


def run_figure(data: Mapping[str, np.ndarray], title: str, skip: float = 0.0, source: str = "",
               fault: str | None = None):
    """The one figure of a run, as the paper shows a run: tracking (Figs. 2, 9), error (3, 10), control
    input (4, 18), observer (5: x4_hat) and the adaptive gain alpha; the last two only when the
    controller has them. Returns the matplotlib Figure (the caller saves and closes it). Needs the
    ``host`` extra (matplotlib; host/extras.py)."""
    require_plotting()
    import matplotlib.pyplot as plt

    r = _Run(data, skip, fault)
    panels = [_panel_tracking, _panel_error, _panel_control]
    if r.has("x4_hat"):
        panels.append(lambda ax, r: _panel_signal(ax, r, "x4_hat", "d_true", "\u2084", "m/s\u00b3"))
    if r.has("alpha"):
        panels.append(_panel_alpha)
    fig, axs = plt.subplots(len(panels), 1, figsize=(10, 1.9 * len(panels) + 0.9), sharex=True,
                            layout="constrained")
    for ax, panel in zip(axs, panels, strict=True):
        panel(ax, r)
        ax.grid(True, lw=0.3, alpha=0.6)
    _finish(fig, axs, title, source, r.xlabel)
    return fig


def _finish(fig, axs, title: str, source: str, xlabel: str = "t [s] from the trajectory's start") -> None:
    axs[0].set_title(title)
    axs[-1].set_xlabel(xlabel)
    if source:
        fig.text(0.005, 0.002, source, fontsize=7, color="#555555", ha="left", va="bottom")


def plot_run(data: Mapping[str, np.ndarray], out_dir: str | Path, *, rig: str | None,
             reference: str | None, controller: str | None, skip: float = 0.0,
             source: str = "", fault: str | None = None) -> list[Path]:
    """Write a run's figures as PNG into ``out_dir``; returns the files written.

    ``<prefix>-run.png`` is the one figure of the run (:func:`run_figure`); ``-tracking``, ``-error``,
    ``-control``, ``-eso`` (x2, x3, x4 estimates against the plant's truth) and ``-pressure`` (p_L,
    p_s) are its panels at full width, one paper figure each. ``prefix`` and the title come from
    :func:`plot_names`; ``skip`` is the fade-in (s); ``fault`` names the red line where the telemetry
    turns FAULT; ``source`` (the simulation or the recording) is
    printed small at the foot, so the title stays the same for the same run made either way.
    Needs the ``host`` extra (matplotlib; host/extras.py).
    """
    require_plotting()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix, title = plot_names(rig, reference, controller)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []

    def save(fig, name: str, what: str) -> None:
        p = out / f"{prefix}-{name}.png"
        fig.savefig(p, dpi=110, metadata={"Title": title, "Description": what, "Source": source})
        plt.close(fig)
        files.append(p)

    save(run_figure(data, title, skip, source, fault), "run", "tracking, error, control, observer")
    r = _Run(data, skip, fault)
    single = [("tracking", "position tracking", _panel_tracking), ("error", "tracking error", _panel_error),
              ("control", "control input", _panel_control)]
    if r.has("p_L"):
        single.append(("pressure", "pressures", _panel_pressure))
    for name, what, panel in single:
        zoom = name == "tracking" and r.indices is not None
        if zoom:  # beside it, where |e| is largest: x_d and y apart, which the full view cannot show
            fig, (ax, az) = plt.subplots(1, 2, figsize=(12, 3.6), layout="constrained",
                                         gridspec_kw={"width_ratios": (3, 1)})
        else:
            fig, ax = plt.subplots(figsize=(10, 3.4), layout="constrained")
        panel(ax, r)
        ax.grid(True, lw=0.3, alpha=0.6)
        if zoom:
            _zoom(ax, az, r)
        _finish(fig, [ax], f"{title}: {what}", source, r.xlabel)
        save(fig, name, what)
    if r.has("x4_hat"):
        fig, axs = plt.subplots(3, 1, figsize=(10, 7), sharex=True, layout="constrained")
        for ax, (est, true, what, unit) in zip(axs, (("x2_hat", "v_true", "\u2082", "m/s"),
                                                      ("x3_hat", "a_true", "\u2083", "m/s\u00b2"),
                                                      ("x4_hat", "d_true", "\u2084", "m/s\u00b3")),
                                               strict=True):
            _panel_signal(ax, r, est, true, what, unit)
            ax.grid(True, lw=0.3, alpha=0.6)
        _finish(fig, axs, f"{title}: ESO estimates", source, r.xlabel)
        save(fig, "eso", "ESO estimates")
    return files


def plot_comparison(runs: Mapping[str, Mapping[str, np.ndarray]], out_dir: str | Path, title: str,
                    prefix: str, skip: float = 0.0) -> list[Path]:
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
        fig, ax = plt.subplots(figsize=(10, 3.6), layout="constrained")
        for i, (ctrl, d) in enumerate(runs.items()):
            r = _Run(d, skip)
            if i == 0:
                r.shade(ax)
                if key == "y":  # first in the legend, drawn over every controller's y
                    ax.plot(r.t, r.d["x_d"] * scale, "k--", lw=0.9, label="x_d (reference)", zorder=5)
            name_ix = ctrl if key != "e" or r.indices is None else \
                f"{ctrl} (M_e {r.indices['max_abs_error'] * 1e3:.3f} mm)"
            ax.plot(r.t, r.d[key] * scale, lw=1.4 if key == "y" else 0.8, label=name_ix, zorder=2 + 0.1 * i)
        ax.set_ylabel(lab)
        ax.grid(True, lw=0.3, alpha=0.6)
        _legend(ax)
        _finish(fig, [ax], f"{title}: {name}", "")
        p = out / f"{prefix}-{name}.png"
        fig.savefig(p, dpi=110, metadata={"Title": f"{title}: {name}"})
        plt.close(fig)
        files.append(p)
    return files
