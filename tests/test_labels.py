"""Behaviour labels: a vocabulary over contact, speed, posture and falling, with paraphrases that map back."""

import numpy as np
import pytest

from lightning_pdiff.qd.labels import (
    Behaviour,
    LabelThresholds,
    behaviour_of,
    classify,
    label_behaviours,
    phrase,
    propagate_labels,
    vocabulary,
)

T = LabelThresholds(speed_edges=(0.5, 1.0, 1.5, 2.0), height_edges=(1.1, 1.2), pitch_edges=(-0.2, 0.1))


def _text(measures, speed, frac=1.0, height=1.15, pitch=0.0, variant=0):
    return phrase("walker2d", classify("walker2d", measures, speed, frac, height, pitch, T), variant)


def test_labels_read_as_the_behaviour():
    assert _text([0.05, 0.9], 1.7) == "quickly hop forward on the left foot"
    assert _text([0.9, 0.05], 1.2) == "hop forward on the right foot"
    assert _text([0.4, 0.5], 0.3) == "very slowly walk forward"
    assert _text([0.4, 0.5], 2.5, height=1.3, pitch=0.3) == "very quickly run forward, upright, leaning back"
    assert _text([0.8, 0.9], 0.0, height=1.0) == "shuffle in place with both feet down, crouched"
    assert _text([0.9, 0.4], 1.2, pitch=-0.5) == "limp forward, leaning on the right foot, leaning forward"
    assert _text([0.1, 0.1], -1.0) == "leap backward"
    assert _text([0.4, 0.5], 2.0, frac=0.1) == "fall over"
    assert _text([0.05, 0.9], 0.7, frac=0.5) == "slowly hop forward on the left foot, then stumble and fall"
    assert _text([0.05, 0.9], 1.7, variant=1) == "hopping forward on the left foot quickly"
    assert _text([0.05, 0.9], 1.7, variant=2) == "move forward quickly by hopping on the left foot"


def test_every_paraphrase_maps_back_to_its_class():
    vocab = vocabulary("walker2d")
    assert len(vocab) > 1000  # the documented vocabulary: every class in three phrasings
    b = classify("walker2d", [0.05, 0.9], 1.7, 1.0, 1.0, 0.3, T)
    texts = {phrase("walker2d", b, v) for v in range(3)}
    assert len(texts) == 3 and {behaviour_of("walker2d", t) for t in texts} == {b}
    assert behaviour_of("walker2d", "a hand-written label") is None
    assert isinstance(behaviour_of("walker2d", "fall over"), Behaviour)


def _random_features(n: int = 1000):
    """Labelling features of ``n`` made-up elites: measures, speeds, lengths (10% fall early), heights, pitches."""
    rng = np.random.default_rng(0)
    measures = rng.uniform(0.0, 1.0, (n, 2))
    speeds = rng.uniform(-0.5, 3.0, n)
    lengths = np.where(rng.random(n) < 0.1, 100.0, 1000.0)
    return measures, speeds, lengths, rng.normal(1.15, 0.05, n), rng.normal(-0.1, 0.2, n)


def test_an_archive_gets_balanced_words_and_many_distinct_labels():
    measures, speeds, lengths, heights, pitches = _random_features()
    labels, classes, t = label_behaviours("walker2d", measures, speeds, lengths, 1000, heights, pitches)
    assert len(set(labels)) >= 60 and len(set(classes)) >= 30
    standing_forward = [c for c, ln, s in zip(classes, lengths, speeds) if ln == 1000 and s > 0.1]
    counts = [sum(c.speed == w for c in standing_forward) for w in ("very slowly", "slowly", "", "quickly")]
    assert max(counts) - min(counts) <= 0.05 * len(standing_forward)  # quintiles
    assert all(behaviour_of("walker2d", s) == c for s, c in zip(labels, classes))
    assert label_behaviours("walker2d", measures, speeds, lengths, 1000, heights, pitches)[0] == labels


def test_the_coarse_level_has_speed_terciles_and_no_posture(tmp_path):
    import dataclasses
    import json

    from lightning_pdiff.qd.labels import read_thresholds

    measures, speeds, lengths, heights, pitches = _random_features()
    fine, fine_classes, _ = label_behaviours("walker2d", measures, speeds, lengths, 1000, heights, pitches)
    labels, classes, t = label_behaviours("walker2d", measures, speeds, lengths, 1000, heights, pitches,
                                          LabelThresholds(level="coarse"))
    assert t.level == "coarse" and len(t.speed_edges) == 2 and t.height_edges == t.pitch_edges == ()
    assert all(c.height == c.pitch == "" for c in classes)
    standing_forward = [c for c, ln, s in zip(classes, lengths, speeds) if ln == 1000 and s > 0.1]
    counts = [sum(c.speed == w for c in standing_forward) for w in ("slowly", "", "quickly")]
    assert max(counts) - min(counts) <= 0.05 * len(standing_forward)  # terciles
    assert len(set(classes)) < len(set(fine_classes))  # fewer, broader classes
    assert all(behaviour_of("walker2d", s) == c for s, c in zip(labels, classes))
    # The thresholds file records the level, and reads back with it.
    path = tmp_path / "x.thresholds.json"
    path.write_text(json.dumps(dataclasses.asdict(t)))
    assert read_thresholds(path) == t
    path.write_text(json.dumps({**dataclasses.asdict(t), "level": "medium"}))
    with pytest.raises(ValueError, match="not a label thresholds file"):
        read_thresholds(path)


def test_hand_written_labels_propagate_to_the_nearest_elite():
    measures = np.array([[0.0, 0.0], [0.1, 0.0], [0.9, 0.9], [1.0, 1.0], [0.45, 0.4]])
    out = propagate_labels(measures, {0: "stand still", 3: "run on both feet"})
    assert out == ["stand still", "stand still", "run on both feet", "run on both feet", "stand still"]
    with pytest.raises(ValueError, match="indices"):
        propagate_labels(measures, {7: "x"})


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
    assert all(behaviour_of("walker2d", v) is not None for v in labels.values())
    assert main(["archive", "label", str(path), "--out", str(out)]) == 2  # never overwrites unasked
    coarse = tmp_path / "coarse.json"
    assert main(["archive", "label", str(path), "--out", str(coarse), "--episodes", "2", "--level", "coarse"]) == 0
    from lightning_pdiff.qd.labels import read_thresholds, thresholds_path

    t = read_thresholds(thresholds_path(coarse))
    assert t.level == "coarse" and t.height_edges == ()
    assert all(behaviour_of("walker2d", v).height == "" for v in json.loads(coarse.read_text()).values())


def test_label_command_propagates_hand_written_labels(tmp_path, capsys):
    import json

    from lightning_pdiff.archive import PolicySpec, load_archive, save_archive
    from lightning_pdiff.cli.main import main
    from lightning_pdiff.testing.fixtures import make_archive

    path = save_archive(make_archive(8, PolicySpec(17, 6, (16, 16)), grid_dims=(5, 5)), tmp_path / "a.safetensors")
    archive = load_archive(path)
    hand = tmp_path / "hand.json"
    hand.write_text(json.dumps({"0": "stand on one leg", "5": "sprint"}))
    out = tmp_path / "labels.json"
    assert main(["archive", "label", str(path), "--from-json", str(hand), "--out", str(out)]) == 0
    labels = json.loads(out.read_text())
    assert labels["0"] == "stand on one leg" and labels["5"] == "sprint"
    expected = propagate_labels(np.asarray(archive.measures), {0: "stand on one leg", 5: "sprint"})
    assert [labels[str(i)] for i in range(8)] == expected
    hand.write_text(json.dumps({"99": "x"}))
    assert main(["archive", "label", str(path), "--from-json", str(hand), "--out", str(tmp_path / "b.json")]) == 2
    assert "outside the archive" in capsys.readouterr().err


def test_label_hits_compare_behaviour_classes_not_strings():
    from types import SimpleNamespace

    from lightning_pdiff.evaluation.label_accuracy import accuracy_summary, label_hits

    archive = SimpleNamespace(env=SimpleNamespace(name="walker2d", episode_length=1000))
    walk = dict(measures=[0.4, 0.4], speed=1.2)
    hop = dict(measures=[0.9, 0.05], speed=1.2)
    feats = {
        "measures": np.array([walk["measures"], hop["measures"], walk["measures"]]),
        "speeds": np.array([walk["speed"], hop["speed"], walk["speed"]]),
        "lengths": np.array([1000.0, 1000.0, 200.0]),  # the third falls early
        "heights": np.full(3, 1.15), "pitches": np.zeros(3),
    }
    walk_label = _text(**walk, variant=2)  # another paraphrase of the same class still counts
    requested = [walk_label, walk_label, walk_label]
    hits, got = label_hits(archive, requested, feats, T)
    assert hits.tolist() == [True, False, False]
    assert got[2] == phrase("walker2d", classify("walker2d", [0.4, 0.4], 1.2, 0.2, 1.15, 0.0, T), 2)
    summary = accuracy_summary("walker2d", requested, hits)
    assert summary["accuracy"] == pytest.approx(1 / 3)
    assert summary["per_label"] == {_text(**walk): {"accuracy": pytest.approx(1 / 3), "count": 3}}
    with pytest.raises(ValueError, match="never writes"):
        label_hits(archive, ["dance the tango"] * 3, feats, T)


def test_label_accuracy_reads_the_archives_own_rollouts_from_the_cache(tmp_path, monkeypatch):
    """The archive's own re-rolled elites (the label noise floor) do not depend on the model: a second labelled
    report on one archive rolls out only the model's policies and gives the same figures."""
    import torch

    from lightning_pdiff.archive import PolicySpec
    from lightning_pdiff.evaluation import label_accuracy as la
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache
    from lightning_pdiff.qd.labels import label_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(6, PolicySpec(17, 6, (16, 16)), grid_dims=(5, 5), episode_length=50)
    labels, thresholds = label_archive(archive, episodes=2, seed=0)
    policies = tuple(torch.as_tensor(np.asarray(a)) for a in (archive.params, archive.obs_mean, archive.obs_var))
    calls = []
    real = la.rollout_features
    monkeypatch.setattr(la, "rollout_features", lambda *a, **k: calls.append(k.get("params") is None) or real(*a, **k))
    cache = RolloutCache(tmp_path / "cache")
    first = la.label_accuracy(archive, labels, thresholds, policies, episodes=2, seed=0, cache=cache)
    assert calls == [False, True] and len(list((tmp_path / "cache").glob("*.npz"))) == 1
    calls.clear()
    second = la.label_accuracy(archive, labels, thresholds, policies, episodes=2, seed=0, cache=cache)
    assert calls == [False]  # only the generated policies
    assert second == first
    # Another seed or episode count is another entry, never a stale hit.
    calls.clear()
    la.label_accuracy(archive, labels, thresholds, policies, episodes=1, seed=0, cache=cache)
    assert calls == [False, True]


def test_label_accuracy_is_one_for_the_elites_that_were_labelled(tmp_path):
    import torch

    from lightning_pdiff.archive import PolicySpec
    from lightning_pdiff.evaluation.label_accuracy import label_accuracy
    from lightning_pdiff.qd.labels import label_archive, read_thresholds, thresholds_path
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(6, PolicySpec(17, 6, (16, 16)), grid_dims=(5, 5), episode_length=50)
    labels, thresholds = label_archive(archive, episodes=2, seed=0)
    own = tuple(torch.as_tensor(np.asarray(a)) for a in (archive.params, archive.obs_mean, archive.obs_var))
    report = label_accuracy(archive, labels, thresholds, own, episodes=2, seed=0)
    # The same policies with the same reset keys and thresholds behave as when they were labelled.
    assert report["label_accuracy"] == 1.0
    assert sum(v["count"] for v in report["label_accuracy_per_label"].values()) == 6
    assert 0.0 <= report["noise_floor_label_accuracy"] <= 1.0
    # Thresholds survive the JSON file `pdiff archive label` writes.
    import dataclasses
    import json

    path = thresholds_path(tmp_path / "labels.json")
    path.write_text(json.dumps(dataclasses.asdict(thresholds)))
    assert read_thresholds(path) == thresholds
    path.write_text(json.dumps({"propagated_from": "hand.json"}))
    with pytest.raises(ValueError, match="not a label thresholds file"):
        read_thresholds(path)
