"""`isr-teleop report` on the simulated rig's three operator styles: every method measured, the
cross-operator spread computed per operator, readable PNGs, and the operator options."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic_datasets import STYLES, default_offline_selector

from app.frontends.cli import main
from app.standardize.report import build_report, ks_distance, parse_operators

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
METHODS = ("isr_reference", "isr_constrained", "uniform", "equal_chord", "douglas_peucker")


@pytest.fixture(scope="session")
def sim_dataset(synthetic_recording):
    return synthetic_recording


@pytest.fixture(scope="module")
def report(sim_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    # The recorder's dataset directory (holding raw/ and isr/) is accepted: the raw one is analysed.
    return build_report(sim_dataset, out, default_offline_selector(sim_dataset / "raw"), operators=STYLES)


def test_report_measures_every_method(report):
    numbers = json.loads(report.json.read_text())
    assert numbers["episodes"] == 3 and numbers["dataset"].endswith("raw")
    methods = numbers["methods"]
    assert set(methods) == set(METHODS)
    frames = [e["frames"] for e in numbers["per_episode"]]
    expected_uniform = np.mean([(len(range(0, n, 3)) + ((n - 1) % 3 != 0)) / n for n in frames])
    assert methods["uniform"]["kept_ratio"] == pytest.approx(expected_uniform)
    assert 0 < methods["isr_constrained"]["kept_ratio"] < 1
    assert methods["douglas_peucker"]["max_deviation_m"] <= 0.005 + 1e-9  # DP's own guarantee
    # Every kept step is >= 5 mm except, at most, the one into the always-kept last frame.
    assert methods["equal_chord"]["pause_fraction"] <= max(1 / (n * 0.05) for n in frames)
    # Constrained ISR passes through every gripper change.
    assert methods["isr_constrained"]["gripper_event_retention"] == 1.0
    for episode in numbers["per_episode"]:
        assert episode["operator"] == STYLES[episode["episode_index"] % 3]
        assert episode["summaries"]["uniform"]["n_kept"] == len(range(0, episode["frames"], 3)) + (
            (episode["frames"] - 1) % 3 != 0)


def test_report_compares_step_sizes_across_operators(report):
    spread = json.loads(report.json.read_text())["spread"]
    for key in ("all_frames", *METHODS):
        assert set(spread[key]["operator_median_step_m"]) == set(STYLES)
        assert spread[key]["operator_spread_cv"] >= 0 and 0 <= spread[key]["operator_max_ks"] <= 1
    # The hurried operator moves farther per recorded frame than the hesitant one (the styles differ).
    raw = spread["all_frames"]["operator_median_step_m"]
    assert raw["hurried"] > raw["hesitant"]
    text = report.markdown.read_text()
    for heading in ("## Per-method summary", "## Is the pacing alike across episodes and operators?",
                    "## Example episodes", "median step steady (mm)", "spread across operators"):
        assert heading in text


def test_report_plots_are_pngs_linked_from_the_markdown(report):
    names = {p.name for p in report.figures}
    assert {"summary.png", "steps_by_operator.png"} <= names
    assert {f"path_episode_{k}.png" for k in range(3)} <= names
    assert {f"speed_episode_{k}.png" for k in range(3)} <= names
    text = report.markdown.read_text()
    for path in report.figures:
        assert path.read_bytes()[:8] == PNG_SIGNATURE and path.stat().st_size > 10_000
        assert f"]({path.name})" in text


def test_report_cli_without_operator_names(sim_dataset, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["report", str(sim_dataset / "raw"), "--out", str(out), "--max-episodes", "2",
                 "--uniform-step", "4"]) == 0
    assert "report on 2 episode(s)" in capsys.readouterr().out
    numbers = json.loads((out / "report.json").read_text())
    assert numbers["operators"] is None and "operator_spread_cv" not in numbers["spread"]["uniform"]
    assert numbers["methods"]["uniform"]["label"] == "uniform 4x"
    assert "No operator names were found" in (out / "report.md").read_text()
    # One task for every episode: --operator-field task groups them all as one operator.
    assert main(["report", str(sim_dataset / "raw"), "--out", str(tmp_path / "t"), "--max-episodes", "2",
                 "--operator-field", "task"]) == 0
    assert main(["report", str(sim_dataset / "raw"), "--out", str(tmp_path / "f"), "--operator-field",
                 "observation.nope"]) == 1
    assert "--operator-field 'observation.nope' is not a feature" in capsys.readouterr().err


def test_ks_distance_and_operator_parsing():
    a = np.array([1.0, 2.0, 3.0])
    assert ks_distance(a, a) == 0.0
    assert ks_distance(a, a + 10) == 1.0
    assert parse_operators(" steady, hesitant ,hurried") == STYLES
    with pytest.raises(ValueError, match="comma-separated"):
        parse_operators(" , ")
