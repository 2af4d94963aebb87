"""MOT metrics: known answers, figures cross-checked between two libraries, `wamival evaluate-tracks`."""

from __future__ import annotations

import datetime
import json

import numpy as np
import pytest

pytest.importorskip("motmetrics", reason="motmetrics is a dev dependency (pip install -e .[dev])")
pytest.importorskip("trackeval", reason="TrackEval is a dev dependency (pip install -e .[dev])")

from trackeval.metrics import CLEAR, Identity  # noqa: E402

from wamival.cli import main  # noqa: E402
from wamival.track import mot  # noqa: E402
from wamival.track.multi_io import TrackRows  # noqa: E402
from wamival.types import GroundTruth  # noqa: E402


def _truths(n_frames: int, n_vehicles: int, rng: np.random.Generator) -> list[GroundTruth]:
    start = rng.uniform(50, 400, (n_vehicles, 2))
    vel = rng.normal(0, 5, (n_vehicles, 2))
    return [
        GroundTruth(f, np.arange(1, n_vehicles + 1), start + f * vel, vel, np.ones(n_vehicles, bool),
                    np.full(n_vehicles, 4.0), np.full(n_vehicles, 2.0))
        for f in range(1, n_frames + 1)
    ]


def _tracks(truths: list[GroundTruth], rng: np.random.Generator, *, noise: float, swap_at: int | None = None,
            drop: float = 0.0, clutter: int = 0) -> TrackRows:
    frames, ids, xy = [], [], []
    for gt in truths:
        tid = gt.ids.copy() + 100
        if swap_at is not None and gt.frame >= swap_at:
            tid[[0, 1]] = tid[[1, 0]]
        keep = rng.random(len(tid)) >= drop
        pts = gt.xy[keep] + rng.normal(0, noise, (int(keep.sum()), 2))
        extra = rng.uniform(50, 400, (clutter, 2))
        frames += [gt.frame] * (int(keep.sum()) + clutter)
        ids += tid[keep].tolist() + list(range(900 + gt.frame * 10, 900 + gt.frame * 10 + clutter))
        xy += pts.tolist() + extra.tolist()
    return TrackRows(np.array(frames), np.array(ids), np.array(xy, np.float64))


def test_perfect_tracks_score_perfectly():
    truths = _truths(10, 5, np.random.default_rng(0))
    m = mot.evaluate_tracks(_tracks(truths, np.random.default_rng(1), noise=0.0), truths)
    assert m["mota"] == 1.0 and m["idf1"] == 1.0 and m["num_switches"] == 0 and m["motp"] == 0.0
    assert m["hota"] == pytest.approx(1.0) and m["gospa"] == 0.0 and m["ospa"] == 0.0


def test_a_swap_is_two_switches_and_lowers_idf1():
    truths = _truths(10, 5, np.random.default_rng(0))
    m = mot.evaluate_tracks(_tracks(truths, np.random.default_rng(1), noise=0.0, swap_at=6), truths)
    assert m["num_switches"] == 2 and m["mota"] == pytest.approx(1 - 2 / 50)
    assert m["idf1"] == pytest.approx(1 - 2 * 5 / 50)  # 2 of 5 vehicles keep their id 5 of their 10 frames
    assert m["gospa"] == 0.0  # GOSPA (no switching penalty) looks at each frame alone


@pytest.mark.parametrize("seed", range(4))
def test_idf1_and_mota_agree_between_motmetrics_and_trackeval(seed):
    """The same figure from two libraries: TrackEval's Identity and CLEAR at similarity threshold 0.5
    (``1 - d / D >= 0.5``, i.e. within D / 2) against motmetrics with a match distance of D / 2."""
    rng = np.random.default_rng(seed)
    truths = _truths(20, 8, rng)
    seq = mot.build_sequences(_tracks(truths, rng, noise=2.0, swap_at=9, drop=0.15, clutter=2), truths)
    data = mot.trackeval_data(seq, max_distance=10.0)
    identity = Identity({"THRESHOLD": 0.5}).eval_sequence(data)
    clear = CLEAR({"THRESHOLD": 0.5, "PRINT_CONFIG": False}).eval_sequence(data)
    ours = mot.motmetrics_summary(seq, max_distance=5.0)
    assert ours["idf1"] == pytest.approx(identity["IDF1"], abs=1e-12)
    assert ours["mota"] == pytest.approx(clear["MOTA"], abs=1e-12)
    assert 0.3 < ours["idf1"] < 0.99  # the case is not trivial


def test_vectorised_cost_matrix_equals_stone_soups():
    from stonesoup.metricgenerator.ospametric import GOSPAMetric, OSPAMetric
    from stonesoup.types.state import State

    rng = np.random.default_rng(3)
    t = datetime.datetime(2009, 1, 1)
    a = [State(rng.uniform(0, 30, (2, 1)), timestamp=t) for _ in range(7)]
    b = [State(rng.uniform(0, 30, (2, 1)), timestamp=t) for _ in range(4)]
    for cls in (GOSPAMetric, OSPAMetric):
        ref, fast = cls(c=10.0, p=1.0), mot._vectorised(cls)(c=10.0, p=1.0)
        for complete in (False, True):
            np.testing.assert_allclose(fast.compute_cost_matrix(a, b, complete),
                                       ref.compute_cost_matrix(a, b, complete), rtol=1e-12)
    ref_gospa = GOSPAMetric(c=10.0, p=1.0).compute_gospa_metric(a, b)[0].value
    fast_gospa = mot._vectorised(GOSPAMetric)(c=10.0, p=1.0).compute_gospa_metric(a, b)[0].value
    assert fast_gospa == pytest.approx(ref_gospa)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    root = tmp_path_factory.mktemp("scene")
    params = preset("small").replace(height=384, width=448)
    write_scene(make_scene("small", seed=3, frames=8, params=params), root / "scene", contact_sheet=False,
                show_progress=False)
    return root / "scene"


def _write(path, header, rows):
    path.write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")


def test_evaluate_tracks_command_json(scene_dir, tmp_path, capsys):
    from wamival.scene.directory import open_scene

    scene = open_scene(scene_dir)
    rows = []
    for f in range(2, 8):
        gt = scene.frame(f).truth
        moving = zip(gt.ids[gt.moving], gt.xy[gt.moving], strict=True)
        rows += [f"{f},{i},{float(x)!r},{float(y)!r}" for i, (x, y) in moving]
    _write(tmp_path / "t.csv", "frame,track_id,x,y", rows)
    assert main(["evaluate-tracks", str(scene_dir), str(tmp_path / "t.csv"), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["mota"] == 1.0 and m["idf1"] == 1.0 and m["frames"] == 6
    assert main(["evaluate-tracks", str(scene_dir), str(tmp_path / "t.csv")]) == 0
    out = capsys.readouterr().out
    assert "MOTA" in out and "HOTA" in out and "GOSPA" in out


@pytest.mark.parametrize(
    ("header", "rows", "message"),
    [
        ("frame,x,y", ["1,2,3"], "missing column(s) track_id; a tracks file starts with the columns"),
        ("frame,track_id,x,y", ["3,1,2,3", "2,1,2,3"], "line 3 is frame 2 after frame 3; frames out of"),
        ("frame,track_id,x,y", ["3,1,2,3", "3,1,4,3"], "track 1 has two rows on frame 3"),
        ("frame,track_id,x,y", ["3,1,a,3"], "line 2 is malformed"),
        ("frame,track_id,x,y", ["30,1,2,3"], "has frame 30 but the scene"),
    ],
)
def test_bad_tracks_files_are_one_line_errors(header, rows, message, scene_dir, tmp_path, capsys):
    _write(tmp_path / "bad.csv", header, rows)
    assert main(["evaluate-tracks", str(scene_dir), str(tmp_path / "bad.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert "bad.csv" in err
