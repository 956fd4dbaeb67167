"""Behaviour labels: deterministic templates over contact, speed and falling."""

import numpy as np

from lightning_pdiff.qd.labels import LabelThresholds, describe, label_behaviours

T = LabelThresholds(slow_speed=0.5, quick_speed=1.5)


def test_templates_read_as_the_behaviour():
    assert describe("walker2d", [0.05, 0.9], 2.0, False, T) == "quickly hop forward on the left foot"
    assert describe("walker2d", [0.9, 0.05], 1.0, False, T) == "hop forward on the right foot"
    assert describe("walker2d", [0.4, 0.5], 0.3, False, T) == "slowly walk forward"
    assert describe("walker2d", [0.4, 0.5], 2.0, False, T) == "quickly run forward"
    assert describe("walker2d", [0.8, 0.9], 0.0, False, T) == "shuffle in place with both feet down"
    assert describe("halfcheetah", [0.1, 0.1], -1.0, False, T) == "bound backward"
    assert describe("walker2d", [0.4, 0.5], 2.0, True, T) == "fall over"


def test_archive_labels_use_speed_terciles_and_fall_threshold():
    rng = np.random.default_rng(0)
    n = 60
    measures = rng.uniform(0.3, 0.5, (n, 2))
    speeds = np.linspace(0.2, 3.0, n)
    lengths = np.full(n, 250.0)
    lengths[:5] = 100.0  # fell
    labels, t = label_behaviours("walker2d", measures, speeds, lengths, episode_length=250)
    assert labels[:5] == ["fall over"] * 5
    moving = labels[5:]
    assert sum(s.startswith("slowly") for s in moving) == sum(s.startswith("quickly") for s in moving)
    assert t.slow_speed < t.quick_speed
    assert label_behaviours("walker2d", measures, speeds, lengths, 250)[0] == labels  # deterministic


def test_label_command_rolls_out_and_writes_research_json(tmp_path):
    import json

    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.cli.main import main
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(6, PolicySpec(17, 6, (16, 16)), grid_dims=(5, 5), episode_length=50)
    path = save_archive(archive, tmp_path / "a.safetensors")
    out = tmp_path / "labels.json"
    assert main(["archive", "label", str(path), "--out", str(out), "--episodes", "2"]) == 0
    labels = json.loads(out.read_text())
    assert sorted(labels, key=int) == [str(i) for i in range(6)]
    assert all(isinstance(v, str) and v for v in labels.values())
    assert main(["archive", "label", str(path), "--out", str(out)]) == 2  # never overwrites unasked
