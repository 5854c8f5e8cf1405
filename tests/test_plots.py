"""The run figures: the same file names and titles from ``hsa-host sim --plot`` and ``hsa-host analyze
--plot`` of a real MCAP recording of the same run, and the panels of the one figure per run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.analysis import indices_of_run, plot_names, run_figure, si_prefix
from hsa_rig.host.record import Recorder
from hsa_rig.host.sim import simulate_named
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from PIL import Image

HOST = [str(Path(sys.executable).parent / "hsa-host")]
FILES = {"run", "tracking", "error", "control", "pressure", "eso"}


def record_sim(path: Path, r) -> None:
    """A real MCAP recording of a simulated run, with the run metadata ``hsa-host run`` writes."""
    meta = {"rig_config": {"name": r.rig}, "reference": r.reference, "controller": r.controller,
            "fade_in": r.skip_s, "gains": r.gains}
    with Recorder(path, "plots", wall0=0.0, metadata=meta) as rec:
        n = len(r.data["t"])
        for i in range(0, n, 100):
            cols = {k: r.data[k][i:i + 100].tolist() for k in TELEMETRY_FIELDS}
            rec.add_telemetry({"n": len(cols["t"]), "fields": cols})


def titles(d: Path) -> dict[str, str]:
    return {p.name: Image.open(p).text["Title"] for p in sorted(d.glob("*.png"))}


def test_sim_and_analyze_write_the_same_files_and_titles(tmp_path):
    args = ["--rig", "bench", "--controller", "astsmc", "--trajectory", "paper-sine"]
    s = subprocess.run([*HOST, "sim", *args, "--plot", str(tmp_path / "sim")], capture_output=True, text=True,
                       timeout=120)
    assert s.returncode == 0, s.stderr
    r = simulate_named("bench", "astsmc", "paper-sine")
    mcap = tmp_path / "run.mcap"
    record_sim(mcap, r)
    a = subprocess.run([*HOST, "analyze", str(mcap), "--plot", str(tmp_path / "rec")], capture_output=True,
                       text=True, timeout=120)
    assert a.returncode == 0, a.stderr
    sim_t, rec_t = titles(tmp_path / "sim"), titles(tmp_path / "rec")
    assert sim_t == rec_t
    assert set(sim_t) == {f"bench-paper-sine-astsmc-{n}.png" for n in FILES}
    assert sim_t["bench-paper-sine-astsmc-run.png"] == "astsmc on paper-sine, rig bench"
    # both commands name the files they wrote
    for out, d in ((s.stdout, "sim"), (a.stdout, "rec")):
        assert {Path(line.split("plot: ", 1)[1]).name for line in out.splitlines()
                if line.startswith("plot: ")} == set(sim_t), d
    assert plot_names("bench", "paper-sine", "astsmc") == ("bench-paper-sine-astsmc",
                                                           "astsmc on paper-sine, rig bench")


def _ylabels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in fig.axes]


def test_run_figure_has_the_papers_panels_shading_and_indices():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = simulate_named("bench", "astsmc", "paper-sine")
    fig = run_figure(r.data, "t", skip=r.skip_s)
    try:
        assert _ylabels(fig) == ["position [mm]", "e [mm]", "u [V]", "x\u0302\u2084 [km/s\u00b3]",
                                 "\u03b1 [10\u00b3 \u221am/s\u00b2]"]
        track, err = fig.axes[0], fig.axes[1]
        labels = [t.get_text() for t in track.get_legend().get_texts()]
        assert labels[:2] == ["fade-in (250 ms)", "evaluation window"]
        assert "y (measured)" in labels and "x_d (reference)" in labels
        # the legend is outside the data: to the right of the axes
        fig.canvas.draw()
        assert track.get_legend().get_window_extent().x0 > track.get_window_extent().x1
        # x_d drawn over y
        lines = {ln.get_label(): ln for ln in track.get_lines()}
        assert lines["x_d (reference)"].get_zorder() > lines["y (measured)"].get_zorder()
        ix = indices_of_run(r.data, skip=r.skip_s)
        text = "\n".join(t.get_text() for t in err.texts)
        assert f"M_e  = {ix['max_abs_error'] * 1e3:.3f} mm" in text
        assert f"\u03c3_e  = {ix['std_abs_error'] * 1e3:.3f} mm" in text
        # the fade-in span starts at the trajectory's start (t = 0) and lasts the fade-in
        spans = [p for p in track.patches if p.get_label().startswith("fade-in")]
        assert (spans[0].get_x(), spans[0].get_width()) == pytest.approx((0.0, 0.25))
    finally:
        plt.close(fig)
    fig = run_figure(simulate_named("bench", "pid", "paper-sine").data, "t", skip=0.25)
    try:  # no observer, no adaptive gain: three panels
        assert _ylabels(fig) == ["position [mm]", "e [mm]", "u [V]"]
    finally:
        plt.close(fig)


def test_si_prefix():
    assert si_prefix(np.array([3e5, -1.0]), "m/s\u00b3") == (1e-3, "km/s\u00b3")
    assert si_prefix(np.array([0.02, np.nan]), "m/s") == (1e3, "mm/s")
    assert si_prefix(np.array([4.0]), "m/s") == (1.0, "m/s")
    assert si_prefix(np.array([np.nan]), "V") == (1.0, "V")
    unit = "m^\u00bd/s\u00b2"
    assert si_prefix(np.array([2.4e3]), unit, prefixable=False) == (1e-3, "10\u00b3 " + unit)
