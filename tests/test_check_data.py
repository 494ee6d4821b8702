"""check-data: a clean dataset passes (exit 0); every kind of damage is found and the bad file is named (exit 1)."""
import json
import shutil
from pathlib import Path

import pytest

from bevbench.cli import main
from bevbench.config import resolve
from bevbench.data import format as fmt
from bevbench.data.check import check_dataset
from bevbench.data.generate import generate_dataset


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "ds"
    cfg = resolve("smoke", {"generate.train": "Town02:00", "generate.val": "", "generate.test": "Town02:01",
                            "generate.frames_train": 3, "generate.frames_test": 2})
    generate_dataset(cfg, out, workers=1, progress=False, texture_cache=tmp_path_factory.mktemp("tex"))
    return out


@pytest.fixture
def ds(clean, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(clean, dst)
    return dst


def test_clean_dataset_exit_0(ds, capsys):
    assert main(["check-data", str(ds), "--quiet"]) == 0
    assert "clean" in capsys.readouterr().out


def _bad(ds):
    problems, _ = check_dataset(ds)
    return {Path(p.path).relative_to(ds).as_posix(): p.message for p in problems}


def test_truncated_and_corrupt_and_missing_files_are_named(ds, capsys):
    rdir = fmt.route_dir(ds, "Town02", 0)
    jpg = fmt.image_path(rdir, "left", 1)
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 2])  # truncated
    png = fmt.bev_path(rdir, 2)
    data = bytearray(png.read_bytes())
    data[40:60] = b"\x00" * 20  # corrupt inside, ends intact
    png.write_bytes(bytes(data))
    fmt.trajectory_path(rdir, 0).unlink()  # missing
    fmt.image_path(fmt.route_dir(ds, "Town02", 1), "rear", 0).write_bytes(b"")  # empty
    bad = _bad(ds)
    assert "truncated JPEG" in bad["Town02/route_00/images/left/000001.jpg"]
    assert "corrupt" in bad["Town02/route_00/bev/000002.png"]
    assert bad["Town02/route_00/trajectory/000000.png"] == "missing file"
    assert bad["Town02/route_01/images/rear/000000.jpg"] == "empty file"
    assert len(bad) == 4
    assert main(["check-data", str(ds), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert out.count("BAD ") == 4 and "000001.jpg" in out


def test_calibration_nan_and_bad_shape(ds):
    rdir = fmt.route_dir(ds, "Town02", 1)
    cal = json.loads((rdir / fmt.CALIBRATION).read_text())
    cal["cameras"]["front"]["K"][0][0] = float("nan")
    (rdir / fmt.CALIBRATION).write_text(json.dumps(cal))
    bad = _bad(ds)
    assert "cameras.front.K" in bad["Town02/route_01/calibration.json"] and "NaN" in bad["Town02/route_01/calibration.json"]
    cal["cameras"]["front"]["K"] = [[1, 0], [0, 1]]
    (rdir / fmt.CALIBRATION).write_text(json.dumps(cal))
    assert "shape" in _bad(ds)["Town02/route_01/calibration.json"]


def test_counts_against_index_and_plan(ds):
    rdir = fmt.route_dir(ds, "Town02", 0)
    index = (rdir / fmt.INDEX).read_text().splitlines()
    (rdir / fmt.INDEX).write_text("\n".join(index[:-1]) + "\n")  # one frame dropped from the index
    bad = _bad(ds)
    assert "manifest plans 3" in bad["Town02/route_00/index.csv"]
    assert "not referenced" in bad["Town02/route_00/images/front/000002.jpg"]  # its files are now orphans


def test_incomplete_route_stray_temp_and_image_size(ds):
    r1 = fmt.route_dir(ds, "Town02", 1)
    (r1 / fmt.INDEX).unlink()  # an interrupted route
    (r1 / "images" / "front" / ".000001.jpg.abc.tmp").write_bytes(b"x")
    import cv2
    import numpy as np

    r0 = fmt.route_dir(ds, "Town02", 0)
    cv2.imwrite(str(fmt.image_path(r0, "front", 0)), np.zeros((10, 10, 3), np.uint8))
    bad = _bad(ds)
    assert "missing index" in bad["Town02/route_01/index.csv"]
    assert "stray temp" in bad["Town02/route_01/images/front/.000001.jpg.abc.tmp"]
    assert "shape" in bad["Town02/route_00/images/front/000000.jpg"]


def test_missing_manifest_and_missing_folder(ds, tmp_path):
    (ds / fmt.MANIFEST).unlink()
    assert "dataset.json" in _bad(ds)
    assert main(["check-data", str(tmp_path / "nope"), "--quiet"]) == 2


# ----------------------------------------------------------------------------------------------- checksums
def rot_jpeg(path):
    """Bit rot that still decodes: 16 bytes in the middle of the entropy-coded scan overwritten (no 0xFF, so
    no marker appears and the end-of-image marker stays)."""
    data = bytearray(path.read_bytes())
    mid = (data.find(b"\xff\xda") + len(data)) // 2
    data[mid : mid + 16] = b"\x55" * 16
    path.write_bytes(bytes(data))


def rot_png(path):
    """Bit rot that still decodes: middle bytes of the PNG's pixel rows changed inside IDAT, with the zlib
    stream and the chunk CRC made consistent again (a bare flip would fail libpng's CRC and not decode)."""
    import struct
    import zlib

    data = path.read_bytes()
    i = data.find(b"IDAT") - 4
    n = struct.unpack(">I", data[i : i + 4])[0]
    raw = bytearray(zlib.decompress(data[i + 8 : i + 8 + n]))
    width, height = struct.unpack(">II", data[16:24])
    row = 1 + width * {0: 1, 2: 3, 6: 4}[data[25]]  # filter byte + 8-bit samples
    mid = (height // 2) * row + 1 + width  # inside the middle row, past its filter byte
    raw[mid : mid + 6] = bytes(255 - b for b in raw[mid : mid + 6])
    body = zlib.compress(bytes(raw), 6)
    chunk = struct.pack(">I", len(body)) + b"IDAT" + body + struct.pack(">I", zlib.crc32(b"IDAT" + body))
    path.write_bytes(data[:i] + chunk + data[i + 12 + n :])


def _decodes(path) -> bool:
    import cv2
    import numpy as np

    return cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR) is not None


def rot_two(ds):
    """A train JPEG (Town02 route 00, frame 1, front) and a BEV PNG (Town02 route 01, frame 0) rotted."""
    jpg = fmt.image_path(fmt.route_dir(ds, "Town02", 0), "front", 1)
    png = fmt.bev_path(fmt.route_dir(ds, "Town02", 1), 0)
    before = jpg.read_bytes(), png.read_bytes()
    rot_jpeg(jpg)
    rot_png(png)
    assert (jpg.read_bytes(), png.read_bytes()) != before and _decodes(jpg) and _decodes(png)
    return jpg, png


def test_bit_rot_that_still_decodes_is_named(ds, capsys):
    assert (fmt.route_dir(ds, "Town02", 0) / fmt.CHECKSUMS).is_file()
    jpg, png = rot_two(ds)
    assert main(["check-data", str(ds), "--quiet", "--no-verify"]) == 0  # what decoding alone sees: nothing
    capsys.readouterr()
    assert main(["check-data", str(ds), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert out.count("BAD ") == 2 and f"BAD {jpg}: checksum mismatch" in out and f"BAD {png}: checksum mismatch" in out
    bad = _bad(ds)
    assert set(bad) == {"Town02/route_00/images/front/000001.jpg", "Town02/route_01/bev/000000.png"}


def test_dataset_without_checksums_is_clean_and_says_so(ds, capsys):
    sums = {r: (fmt.route_dir(ds, *r) / fmt.CHECKSUMS).read_bytes() for r in fmt.list_routes(ds)}
    for r in sums:
        (fmt.route_dir(ds, *r) / fmt.CHECKSUMS).unlink()  # as written before checksums existed
    assert main(["check-data", str(ds), "--quiet"]) == 0
    assert "carries no checksums" in capsys.readouterr().out
    # --add-checksums records them from the files as they are (here: as the generator wrote them)
    assert main(["check-data", str(ds), "--quiet", "--add-checksums"]) == 0
    assert {r: (fmt.route_dir(ds, *r) / fmt.CHECKSUMS).read_bytes() for r in sums} == sums
    assert main(["check-data", str(ds), "--quiet"]) == 0
    assert "files verified" in capsys.readouterr().out


#: Library noise the quiet console must not show (Lightning's tips and INFO, its checkpoint-folder warning,
#: third-party deprecations, MLflow's INFO): docs/training.md "Console output".
NOISE = ("Tip:", "litlogger", "litmodels", "exists and is not empty", "_pytree", "is deprecated", "GPU available",
         "TPU available", "Creating initial MLflow database", "Loading `train_dataloader`")


def test_train_skip_bad_skips_exactly_the_rotted_frames_on_a_quiet_console(ds, tmp_path):
    """The smoke train through the CLI on a dataset with one rotted JPEG (train route) and one rotted BEV PNG
    (val route): --skip-bad drops exactly those two frames, names them, and the console carries none of NOISE."""
    import os
    import subprocess
    import sys

    import mlflow

    jpg, png = rot_two(ds)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [sys.executable, "-m", "bevbench.cli", "train", "--preset", "smoke", "--data", str(ds), "--skip-bad", "--train-routes", "Town02:00",
           "--val-routes", "Town02:01", "--tracking-uri", uri, "--set", f"train.runs_dir={tmp_path / 'runs'}"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    assert "route_00: skipped 1 of 3 frames" in out and "frame 1 (images/front/000001.jpg: checksum mismatch" in out
    assert "route_01: skipped 1 of 2 frames" in out and "frame 0 (bev/000000.png: checksum mismatch" in out
    assert out.count("skipped 1 of") == 2
    for line in NOISE:
        assert line not in out, f"{line!r} on the console:\n{out[-3000:]}"
    # the run's MLflow dataset input: this folder, its digest, what the run loaded
    client = mlflow.MlflowClient(uri)
    run = client.search_runs([e.experiment_id for e in client.search_experiments()])[0]
    (inp,) = run.inputs.dataset_inputs
    assert inp.dataset.name == "ds" and inp.dataset.digest == fmt.dataset_digest(ds) and str(ds) in inp.dataset.source
    tags = {t.key: t.value for t in inp.tags}
    assert tags["frames.train"] == "2" and tags["frames.val"] == "1" and tags["routes.train"] == "Town02:00"
    assert json.loads(inp.dataset.profile)["frames"] == {"train": 3, "test": 2} and json.loads(inp.dataset.profile)["checksums"] == "crc32"
