"""Fuzz test of every file reader: malformed CSV, TOML, JSON, npz/npy and safetensors files.

Each reader gets at least 2,000 generated files (Hypothesis, derandomised: the same files on every run):
mutations of a valid file (a cell, a byte, an array or a header entry changed to a tricky value),
free-form content of the right kind, and random bytes. A reader must return a valid result or raise
the package's :class:`~wamival.errors.InputError` naming the file; any other exception (a ``KeyError``,
an ``OverflowError``, a NumPy warning, which the suite turns into an error) or an example slower than the
deadline fails the test.
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import struct
import tempfile
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import save as save_bytes
from safetensors.torch import save_file

from wamival.config import Config
from wamival.detect.cnn import DetectionRefinementNet
from wamival.detect.commands import read_stages
from wamival.detect.detections_io import COLUMNS as DET_COLUMNS
from wamival.detect.detections_io import read_detections_csv
from wamival.detect.models import _load_into, read_model_card
from wamival.dnntest.commands import read_inputs
from wamival.errors import InputError
from wamival.scene.directory import read_scene_json
from wamival.scene.groundtruth import COLUMNS as TRUTH_COLUMNS
from wamival.scene.groundtruth import read_ground_truth_csv
from wamival.scene.homographies import COLUMNS as HOM_COLUMNS
from wamival.scene.homographies import read_homographies_csv
from wamival.scene.wpafb import read_wpafb_truth
from wamival.track.multi_io import read_tracks_csv
from wamival.track.track_io import COLUMNS as TRACK_COLUMNS
from wamival.track.track_io import read_track_csv
from wamival.types import FrameDetections, GroundTruth

EXAMPLES = 2000
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=timedelta(seconds=5),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], print_blob=True)

#: Cell values that have broken readers: non-finite and huge numbers, signs, blanks, separators, NUL,
#: bytes that are not UTF-8 (as surrogates, written back as the raw bytes), ids beyond 2^53.
TRICKY = ["nan", "inf", "-inf", "-1", "0", "1e400", "-0", "", " ", "1.5", "2", "7", "abc", '"', ",", ";",
          "\x00", "\udcff\udcfe", "9007199254740993", "99999999999999999999999", "0x10", "1_0", "١",
          "True", "[]", "{}", "\n", "\r\n", "1,2", "-9223372036854775809"]
TEXT = "abcXYZ019 ,;.-_\"'\t\n\x00é€\udcff"
FLOATS = [float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e308, 5e-324, 1.5]


class Gen:
    """The generator of one example, seeded by the single integer Hypothesis draws for it.

    Every choice comes from a :class:`random.Random` of that seed: one draw per example instead of
    dozens, which keeps 2,000 examples per reader at about a millisecond each. The examples stay
    deterministic (Hypothesis is derandomised) and a failing one is printed with its bytes.
    """

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def boolean(self) -> bool:
        return self.rng.random() < 0.5

    def integer(self, low: int, high: int) -> int:
        return self.rng.randint(low, high)

    def choice(self, values: list | tuple) -> object:
        return values[self.rng.randrange(len(values))]

    def binary(self, size: int) -> bytes:
        return self.rng.randbytes(self.rng.randint(0, size))

    def text(self, size: int) -> str:
        return "".join(self.choice(TEXT) for _ in range(self.rng.randint(0, size)))

    def number(self) -> float | int:
        kind = self.rng.randrange(3)
        if kind == 0:
            return self.rng.randint(-(2**70), 2**70)
        if kind == 1:
            return self.choice(FLOATS)
        return self.rng.uniform(-1, 1) * 10.0 ** self.rng.randint(-300, 300)

    def cell(self) -> str:
        kind = self.rng.randrange(4)
        if kind == 0:
            return self.choice(TRICKY)
        if kind == 1:
            return repr(self.number())
        if kind == 2:
            return str(self.rng.randint(-(2**70), 2**70))
        return self.text(6)

    def json_value(self, depth: int = 0) -> object:
        kind = self.rng.randrange(8 if depth < 3 else 6)
        if kind == 0:
            return None
        if kind == 1:
            return self.boolean()
        if kind in (2, 3):
            value = self.number()
            return value if isinstance(value, int) or value == value else None  # JSON has no nan
        if kind in (4, 5):
            return self.text(5)
        if kind == 6:
            return [self.json_value(depth + 1) for _ in range(self.rng.randint(0, 3))]
        return {self.text(6): self.json_value(depth + 1) for _ in range(self.rng.randint(0, 3))}


def generated(make: Callable[[Gen], bytes], raw_size: int = 200) -> st.SearchStrategy[bytes]:
    """Files made by ``make`` from a seed, a quarter of them free random bytes instead."""
    return st.one_of(st.binary(max_size=raw_size),
                     st.integers(0, 2**64 - 1).map(lambda seed: make(Gen(seed))),
                     st.integers(0, 2**64 - 1).map(lambda seed: make(Gen(seed))),
                     st.integers(0, 2**64 - 1).map(lambda seed: make(Gen(seed))))


def _bytes(text: str) -> bytes:
    return text.encode("utf-8", "surrogateescape")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A directory for the generated files (Hypothesis examples cannot use function-scoped fixtures), in
    memory where the machine has a tmpfs: each example writes and opens a file, which costs ~1 ms on
    a loaded disk."""
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        path = Path(tempfile.mkdtemp(prefix="wamival-fuzz-", dir=shm))
        yield path
        shutil.rmtree(path, ignore_errors=True)
    else:
        yield tmp_path_factory.mktemp("fuzz")


def csv_files(header: tuple[str, ...], valid_rows: list[list[str]]) -> st.SearchStrategy[bytes]:
    """A valid CSV with cells replaced by tricky ones, rows dropped or repeated, the header mangled;
    or random rows; or random bytes."""

    def make(g: Gen) -> bytes:
        head = list(header)
        if g.integer(0, 3) == 0:
            head = [g.choice([*header, "x", "", "FRAME"]) for _ in range(g.integer(0, len(header) + 2))]
        if g.integer(0, 3) == 0:  # free-form rows
            rows = [[g.cell() for _ in range(g.integer(0, len(header) + 1))] for _ in range(g.integer(0, 3))]
        else:
            rows = [list(r) for r in valid_rows]
            for _ in range(g.integer(0, 4)):
                i = g.integer(0, len(rows) - 1)
                rows[i][g.integer(0, len(rows[i]) - 1)] = g.cell()
            if g.boolean():
                rows.insert(g.integer(0, len(rows)), list(g.choice(rows)))
            if g.boolean():
                rows.pop(g.integer(0, len(rows) - 1))
        lines = [",".join(head)] + [",".join(r) for r in rows]
        return _bytes("\n".join(lines) + g.choice(["\n", "", "\n\n"]))

    return generated(make)


def check_reader(path: Path, content: bytes, read: Callable[[Path], object]) -> object | None:
    """Write ``content`` to ``path`` and read it: a result, or None after a clean InputError."""
    path.write_bytes(content)
    try:
        return read(path)
    except InputError as exc:
        assert str(path) in str(exc) or path.name in str(exc), f"the error does not name the file: {exc}"
        return None


# ----------------------------------------------------------------------------------------------- CSV

TRUTH_ROWS = [["1", "5", "10.0", "20.0", "1.0", "0.0", "1", "4.5", "2.0"],
              ["2", "5", "11.0", "20.0", "1.0", "0.0", "0", "nan", "nan"],
              ["2", "9007199254740993", "50.0", "60.0", "0.0", "0.0", "1", "4.5", "2.0"]]


@FUZZ
@given(content=csv_files(TRUTH_COLUMNS, TRUTH_ROWS))
def test_ground_truth_csv(scratch: Path, content: bytes) -> None:
    truths = check_reader(scratch / "ground_truth.csv", content,
                          lambda p: read_ground_truth_csv(p, n_frames=3))
    if truths is not None:
        assert isinstance(truths, dict)
        for frame, gt in truths.items():
            assert 1 <= frame <= 3 and isinstance(gt, GroundTruth)
            assert np.all(np.isfinite(gt.xy)) and gt.ids.dtype == np.int64


HOM_ROWS = [["1", "2", "1", "0", "2.5", "0", "1", "-1", "0", "0", "1"],
            ["2", "3", "1.01", "0", "0", "0", "1", "0", "1e-6", "0", "1"]]


@FUZZ
@given(content=csv_files(HOM_COLUMNS, HOM_ROWS))
def test_homographies_csv(scratch: Path, content: bytes) -> None:
    hom = check_reader(scratch / "homographies.csv", content, read_homographies_csv)
    if hom is not None:
        assert np.all(np.isfinite(hom.matrices)) and np.all(hom.from_frames >= 1)


DET_ROWS = [["1", "10.5", "20.5", "direct", "0.9", "0", "0", "-1"],
            ["2", "11.5", "20.5", "regressed", "0.7", "1", "2", "3"],
            ["3", "12.5", "20.5", "direct", "0.8", "0", "0", "-1"]]


@FUZZ
@given(content=csv_files(DET_COLUMNS, DET_ROWS))
def test_detections_csv(scratch: Path, content: bytes) -> None:
    frames = check_reader(scratch / "detections.csv", content, read_detections_csv)
    if frames is not None:
        numbers = [fd.frame for fd in frames]
        assert all(isinstance(fd, FrameDetections) for fd in frames)
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers))) and numbers[0] >= 1


WPAFB_HEADER = ("FRAME_NUMBER", "TRACK_ID", "X", "Y")
WPAFB_ROWS = [["100", "7", "10.0", "20.0"], ["101", "7", "12.0", "20.0"],
              ["101", "9007199254740993", "30.0", "40.0"]]


@FUZZ
@given(content=csv_files(WPAFB_HEADER, WPAFB_ROWS))
def test_wpafb_truth_csv(scratch: Path, content: bytes) -> None:
    truths = check_reader(scratch / "truth.csv", content, lambda p: read_wpafb_truth(p, n_frames=3))
    if truths is not None:
        assert sorted(truths) == [1, 2, 3]



_COV = ["25.0", "0.0", "0.0", "0.0", "25.0", "0.0", "0.0", "9.0", "0.0", "9.0"]
TRACK_ROWS = [["6", "10.0", "20.0", "1.0", "0.0", *_COV, "lp:w1:p3", "4", "0.5", "0", "0", "0"],
              ["7", "11.0", "20.0", "1.0", "0.0", *_COV, "", "-1", "inf", "1", "0", "0"],
              ["8", "12.0", "20.0", "1.0", "0.0", *_COV, "dr:w2", "0", "1.25", "0", "0", "1"]]


@FUZZ
@given(content=csv_files(TRACK_COLUMNS, TRACK_ROWS))
def test_track_csv(scratch: Path, content: bytes) -> None:
    track = check_reader(scratch / "track.csv", content, read_track_csv)
    if track is not None:
        frames = [s.frame for s in track.steps]
        assert frames == list(range(frames[0], frames[0] + len(frames))) and frames[0] >= 1
        assert all(np.all(np.isfinite(s.mean)) and np.all(np.isfinite(s.covariance)) for s in track.steps)


TRACKS_HEADER = ("frame", "track_id", "x", "y")
TRACKS_ROWS = [["1", "1", "10.0", "20.0"], ["1", "2", "30.0", "40.0"], ["2", "1", "11.0", "20.5"]]


@FUZZ
@given(content=csv_files(TRACKS_HEADER, TRACKS_ROWS))
def test_tracks_csv(scratch: Path, content: bytes) -> None:
    rows = check_reader(scratch / "tracks.csv", content, read_tracks_csv)
    if rows is not None:
        pairs = list(zip(rows.frame.tolist(), rows.track_id.tolist(), strict=True))
        assert len(set(pairs)) == len(pairs) and rows.frame.min() >= 1


def test_ids_beyond_2_53_stay_distinct(tmp_path: Path) -> None:
    """Ids that a float64 would merge (2^53 + 1 and 2^53) are two vehicles in both truth readers."""
    big = 2**53
    gt = tmp_path / "ground_truth.csv"
    gt.write_text(",".join(TRUTH_COLUMNS) + f"\n1,{big},1,1,0,0,1,4,2\n1,{big + 1},9,9,0,0,1,4,2\n")
    assert read_ground_truth_csv(gt)[1].ids.tolist() == [big, big + 1]
    wp = tmp_path / "truth.csv"
    wp.write_text(f"FRAME_NUMBER,TRACK_ID,X,Y\n100,{big},1,1\n100,{big + 1},9,9\n")
    assert read_wpafb_truth(wp, n_frames=1)[1].ids.tolist() == [big, big + 1]
    wp.write_text(f"FRAME_NUMBER,TRACK_ID,X,Y\n100,{big}.0,1,1\n100,{big + 1}.0,9,9\n")
    with pytest.raises(InputError, match="beyond 2\\^53"):
        read_wpafb_truth(wp, n_frames=1)


# ---------------------------------------------------------------------------------------------- TOML

TOML_KEYS = ["scene.frames", "scene.seed", "track.sigma_q", "track.initial_std", "cnn.threads",
             "validate.attack_budget", "validate.epsilon", "validate.starts", "validate.report_tests",
             "refine.dr_threshold", "dnntest.input_range", "wpafb.moving_threshold_px", "nosuch.key",
             "track.nosuch"]
TOML_VALUES = ["nan", "inf", "-inf", "-1", "0", "1e400", "1" + "0" * 400, "3", "2.5", '"abc"', "true",
               "[1, 2]", "[[1, 2], [3, 4]]", "[nan, 1]", "{a = 1}", "[]", '"\udcff"', "0x7fffffffffffffff",
               "[" * 60 + "]" * 60, "1979-05-27"]


def _toml_file(g: Gen) -> bytes:
    lines = []
    for key in sorted({g.choice(TOML_KEYS) for _ in range(g.integer(0, 5))}):
        section, name = key.split(".")
        value = g.choice(TOML_VALUES) if g.boolean() else g.cell()
        lines.append(f"[{section}]\n{name} = {value}")
    if g.integer(0, 3) == 0:
        lines.append(g.text(20))
    return _bytes("\n".join(lines))


toml_files = generated(_toml_file)


@FUZZ
@given(content=toml_files)
def test_config_toml(scratch: Path, content: bytes) -> None:
    config = check_reader(scratch / "config.toml", content, Config.from_toml)
    if config is not None:
        assert isinstance(config, Config)
        values = [config.track.sigma_q, config.validate.attack_budget, *config.track.initial_std]
        assert np.all(np.isfinite(values))


# ---------------------------------------------------------------------------------------------- JSON

def _scene_json_file(g: Gen) -> bytes:
    if g.integer(0, 2) == 0:
        return json.dumps(g.json_value()).encode()
    meta: dict[str, object] = {"source": "synthetic", "frames": 3, "shape": [4, 5]}
    for _ in range(g.integer(0, 3)):
        meta[g.choice(["frames", "shape", "source"])] = g.json_value()
    text = json.dumps(meta)
    if g.boolean():  # cut it short, or splice in bytes
        at = g.integer(0, len(text))
        text = text[:at] + g.choice(["", "\udcff", "[" * 3000, "\x00"])
    return _bytes(text)


scene_json_files = generated(_scene_json_file)


@FUZZ
@given(content=scene_json_files)
def test_scene_json(scratch: Path, content: bytes) -> None:
    meta = check_reader(scratch / "scene.json", content, read_scene_json)
    if meta is not None:
        assert isinstance(meta, dict)
        frames = meta.get("frames", 1)
        assert isinstance(frames, int) and frames >= 1



def _card_file(g: Gen) -> bytes:
    if g.integer(0, 2) == 0:
        return json.dumps(g.json_value()).encode()
    arch: dict[str, object] = {"n_previous": 3, "dr_window": 21, "lp_window": 45, "lp_output": 15}
    for _ in range(g.integer(0, 3)):
        arch[g.choice(sorted(arch))] = g.json_value() if g.boolean() else g.integer(-5, 10**7)
    return json.dumps({"architecture": arch}).encode()


card_files = generated(_card_file)


@FUZZ
@given(content=card_files)
def test_model_card_json(scratch: Path, content: bytes) -> None:
    result = check_reader(scratch / "model_card.json", content, lambda p: read_model_card(p.parent))
    if result is not None:
        _, params = result
        assert params["lp_window"] % params["lp_output"] == 0 and params["dr_window"] % 2 == 1


# ----------------------------------------------------------------------------------------------- npz


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


ARRAYS = [np.zeros(0), np.zeros((2, 2)), np.array(["a", "b"]), np.array([1, 2], np.int64),
          np.array([np.nan, np.inf]), np.zeros((1, 1, 3, 3), np.float32), np.array(True),
          np.array([1 + 2j]), np.array([3, -1], np.int64), np.array([1e39]), np.ones((2, 1, 2, 2), np.uint8)]


def _array(g: Gen) -> np.ndarray:
    if g.boolean():
        return g.choice(ARRAYS)
    values = np.array([g.number() if g.boolean() else g.choice(FLOATS) for _ in range(g.integer(0, 4))],
                      np.float64)
    with np.errstate(over="ignore"):  # huge values become inf in float32: inputs the readers must refuse
        return values.astype(g.choice([np.float32, np.float64]))


STAGES = {"frames": np.array([1, 2], np.int64), "counts": np.array([1, 2], np.int64),
          "xy": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
          "dr_prob": np.array([0.5, 0.2, 0.9], np.float32),
          "flags": np.array(["warm-up", ""])}


def npz_files(valid: dict[str, np.ndarray]) -> st.SearchStrategy[bytes]:
    def make(g: Gen) -> bytes:
        arrays = dict(valid)
        for _ in range(g.integer(0, 3)):
            name = g.choice([*valid, "extra"])
            if g.boolean():
                arrays[name] = _array(g)
            else:
                arrays.pop(name, None)
        data = _npz(arrays)
        if g.boolean():  # truncated or with a flipped byte
            at = g.integer(0, max(len(data) - 1, 0))
            data = data[:at] if g.boolean() else data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]
        return data

    return generated(make, raw_size=300)


@FUZZ
@given(content=npz_files(STAGES))
def test_stages_npz(scratch: Path, content: bytes) -> None:
    stages = check_reader(scratch / "det_stages.npz", content,
                          lambda p: read_stages(p.with_name("det.csv"), 0.3))
    if stages is not None:
        assert set(stages) == {"background", "dr"}



def _npy_file(g: Gen) -> bytes:
    if g.integer(0, 2) == 0:
        return _npz({"inputs": _array(g)} if g.boolean() else {"other": np.zeros(2)})
    buffer = io.BytesIO()
    np.save(buffer, _array(g))
    data = buffer.getvalue()
    if g.boolean():
        data = data[:g.integer(0, len(data) - 1)] + g.binary(8)
    return data


npy_files = generated(_npy_file, raw_size=300)


@FUZZ
@given(content=npy_files)
def test_dnntest_inputs_npy(scratch: Path, content: bytes) -> None:
    inputs = check_reader(scratch / "inputs.npy", content, lambda p: read_inputs(str(p), "--inputs"))
    if inputs is not None:
        assert inputs.ndim == 4 and inputs.dtype == np.float32 and np.all(np.isfinite(inputs))



def test_pickles_are_refused_without_inviting_allow_pickle(tmp_path: Path) -> None:
    path = tmp_path / "inputs.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled Python objects, which wamival never loads") as info:
        read_inputs(str(path), "--inputs")
    assert "allow_pickle" not in str(info.value)


# ------------------------------------------------------------------------------------------ safetensors

SMALL_DR = DetectionRefinementNet(n_previous=1, window=5)


VALID_WEIGHTS = save_bytes({k: v.detach().to(torch.float16 if v.is_floating_point() else v.dtype).contiguous()
                            for k, v in SMALL_DR.state_dict().items()})
_NET = DetectionRefinementNet(n_previous=1, window=5)  # loaded into again and again
DTYPES = ["F16", "F32", "F64", "I8", "U8", "I64", "BOOL", "BF16", "XX", ""]


def _safetensors_file(g: Gen) -> bytes:
    n = struct.unpack("<Q", VALID_WEIGHTS[:8])[0]
    header = json.loads(VALID_WEIGHTS[8:8 + n])
    payload = VALID_WEIGHTS[8 + n:]
    names = [k for k in header if k != "__metadata__"]
    for _ in range(g.integer(0, 3)):
        name = g.choice(names)
        what = g.integer(0, 4)
        if what == 0:
            header[name]["dtype"] = g.choice(DTYPES)
        elif what == 1:
            header[name]["shape"] = [g.integer(-1, 2**40) for _ in range(g.integer(0, 4))]
        elif what == 2:
            header[name]["data_offsets"] = [g.integer(-1, 2**40) for _ in range(g.integer(0, 3))]
        elif what == 3 and len(names) > 1:
            header.pop(name)
            names.remove(name)
        else:
            header[g.text(5)] = g.json_value()
    body = json.dumps(header).encode()
    data = struct.pack("<Q", len(body)) + body + payload
    kind = g.integer(0, 3)
    if kind == 1:
        at = g.integer(0, len(data) - 1)
        data = data[:at] + (g.binary(4) if g.boolean() else b"")
    elif kind == 2:
        data = struct.pack("<Q", g.integer(0, 2**64 - 1)) + data[8:]
    return data


safetensors_files = generated(_safetensors_file, raw_size=300)


@FUZZ
@given(content=safetensors_files)
def test_safetensors_weights(scratch: Path, content: bytes) -> None:
    def load(path: Path) -> DetectionRefinementNet:
        _load_into(_NET, path)
        return _NET

    net = check_reader(scratch / "dr.safetensors", content, load)
    if net is not None:
        assert all(torch.all(torch.isfinite(v.float())) for v in net.state_dict().values())


def test_int8_weights_of_the_right_shapes_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "dr.safetensors"
    save_file({k: (v.to(torch.int8) if v.is_floating_point() else v).contiguous()
               for k, v in SMALL_DR.state_dict().items()}, str(path))
    with pytest.raises(InputError, match="weights must be float16 or float32"):
        _load_into(DetectionRefinementNet(n_previous=1, window=5), path)
