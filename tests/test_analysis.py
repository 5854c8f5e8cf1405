"""The paper's indices (Table 2) on signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hsa_rig.host.analysis import compute_indices, evaluation_mask, format_table, indices_of_run


def test_indices_of_a_sine_error() -> None:
    t = np.arange(0, 1, 1e-4)
    e = 2e-3 * np.sin(2 * np.pi * 5 * t)
    ix = compute_indices(e)
    assert ix["max_abs_error"] == pytest.approx(2e-3, rel=1e-6)
    assert ix["mean_abs_error"] == pytest.approx(2e-3 * 2 / math.pi, rel=1e-4)
    assert ix["std_error"] == pytest.approx(2e-3 / math.sqrt(2), rel=1e-4)
    assert ix["std_abs_error"] == pytest.approx(2e-3 * math.sqrt(0.5 - 4 / math.pi**2), rel=1e-3)
    # why the paper's sigma_e < mu_e must be std(|e|): for zero-mean e, std(e) >= mean|e|
    assert ix["std_error"] > ix["mean_abs_error"] > ix["std_abs_error"]


def test_indices_refuse_empty_and_nan() -> None:
    with pytest.raises(ValueError, match="no samples"):
        compute_indices(np.array([]))
    with pytest.raises(ValueError, match="1 non-finite"):
        compute_indices(np.array([0.0, math.nan, 1.0]))


def test_evaluation_window_skips_fade_and_non_running() -> None:
    t = np.arange(10) * 0.1
    state = np.array([0, 1, 2, 2, 2, 2, 2, 2, 1, 1])
    e = np.array([9, 9, 5, 5, 1, -2, 1, 1, 9, 9], dtype=float)
    data = {"t": t, "state": state, "e": e}
    m = evaluation_mask(data, skip=0.2)
    assert m.tolist() == [False] * 4 + [True] * 4 + [False] * 2
    assert indices_of_run(data, skip=0.2)["max_abs_error"] == 2.0
    with pytest.raises(ValueError, match="no RUNNING samples"):
        indices_of_run({"t": t, "state": np.zeros(10), "e": e})


def test_table_prints_mm() -> None:
    """Every number in its own column, in mm: the row's values (m) differ from each other and from
    the paper's, so a column printed in metres, or a swapped one, shows."""
    row = {"rig": "bench", "reference": "paper-sine", "controller": "pid", "max_abs_error": 2.345e-3,
           "mean_abs_error": 1.234e-3, "std_error": 0.987e-3, "std_abs_error": 0.456e-3,
           "paper": [6.147e-3, 1.682e-3, 1.225e-3]}
    head, _, line = format_table([row]).splitlines()
    assert head.endswith("[mm]")
    assert line.split() == ["bench", "paper-sine", "pid", "2.345", "1.234", "0.987", "0.456", "|",
                            "6.147", "1.682", "1.225"]
    head, _, line = format_table([row], with_paper=False).splitlines()
    assert head.endswith("[mm]") and "paper" not in head
    assert line.split() == ["bench", "paper-sine", "pid", "2.345", "1.234", "0.987", "0.456"]
