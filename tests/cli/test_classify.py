"""``stacklsh classify``: one label per point in order, every output format, and one clear line for bad input."""

import numpy as np
import pytest

from cli.main import main
from stacklsh import StackedLSHClassifier, save_model
from stacklsh.classes import ASPRS_CODE_OF_CLASS
from stacklsh.io import read_cloud, read_ply
from stacklsh.synthetic import street_scene


def test_classify_writes_one_label_per_point_in_order(tmp_path, capsys):
    points, labels = street_scene(15_000, seed=3)
    # C=0.001 and 2 folds: 7 s of fit where the defaults and 3 folds take 21 s
    model = StackedLSHClassifier(bits=4, folds=2, C=0.001).fit(points, labels)
    save_model(model, tmp_path / "m.slh")
    test_points, _ = street_scene(12_000, seed=4)
    np.save(tmp_path / "cloud.npy", test_points)
    code = main(["classify", "--model", str(tmp_path / "m.slh"), str(tmp_path / "cloud.npy"),
                 "--out", str(tmp_path / "labels.npy"), "--quiet"])
    assert code == 0
    out = np.load(tmp_path / "labels.npy")
    assert out.dtype == np.uint8 and out.shape == (12_000,)
    # in tiles with the model's halo: the labels of the whole cloud
    assert np.array_equal(out, model.predict(test_points))
    assert "12,000 points labelled" in capsys.readouterr().out


def test_classify_collects_rarely_and_gives_the_collector_back_as_it_was(monkeypatch, tmp_path, capsys):
    import gc

    import cli.classify as classify

    seen = []

    def failing_run(args):
        seen.append(gc.get_threshold()[0])
        raise ValueError("a malformed cloud")

    before = gc.get_threshold()
    monkeypatch.setattr(classify, "_classify", failing_run)
    assert main(["classify", str(tmp_path / "c.npy"), "--model", str(tmp_path / "m.slh"), "--out", str(tmp_path / "o.npy"), "--quiet"]) == 2
    assert seen == [classify.CLASSIFY_GC_THRESHOLD] and gc.get_threshold() == before
    assert "a malformed cloud" in capsys.readouterr().err


def test_a_full_disk_is_one_line_naming_the_output_and_the_old_file_stays(sample_las, tiny_model, tmp_path, capsys, monkeypatch):
    import errno
    import os

    _, model_path = tiny_model
    real_fsync = os.fsync

    def full(fd):
        if not os.path.isdir(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    for name in ("out.las", "out.ply"):
        out = tmp_path / name
        out.write_bytes(b"an earlier run's labels")
        monkeypatch.setattr(os, "fsync", full)
        code = main(["classify", str(sample_las), "--model", str(model_path), "--out", str(out), "--quiet"])
        monkeypatch.setattr(os, "fsync", real_fsync)
        err = capsys.readouterr().err
        assert code == 1, err
        assert f"stacklsh classify: error: cannot write {out}: No space left on device" in err and "Traceback" not in err
        assert out.read_bytes() == b"an earlier run's labels"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_a_pcds_rows_without_a_return_get_label_255_in_their_place(tiny_model, tmp_path, capsys):
    from stacklsh.io import pcd_bytes

    _, model_path = tiny_model
    points, _ = street_scene(3_000, seed=8)
    organised = np.full((4_000, 3), np.nan)
    rows = np.sort(np.random.default_rng(2).choice(4_000, 3_000, replace=False))
    organised[rows] = points  # an organised scan's pixels without a return are NaN
    (tmp_path / "scan.pcd").write_bytes(pcd_bytes(organised, np.zeros(4_000, np.uint8)))
    (tmp_path / "dense.pcd").write_bytes(pcd_bytes(points, np.zeros(3_000, np.uint8)))
    for name in ("scan", "dense"):
        assert main(["classify", str(tmp_path / f"{name}.pcd"), "--model", str(model_path), "--out", str(tmp_path / f"{name}.npy"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "3,000 points labelled (1,000 rows of the file without a return: label 255)" in out
    scan, dense = np.load(tmp_path / "scan.npy"), np.load(tmp_path / "dense.npy")
    assert scan.shape == (4_000,) and np.array_equal(scan[rows], dense)
    assert (np.delete(scan, rows) == 255).all() and (dense != 255).all()
    assert main(["classify", str(tmp_path / "scan.pcd"), "--model", str(model_path), "--out", str(tmp_path / "scan.ply"), "--quiet"]) == 0
    written = read_ply(tmp_path / "scan.ply")  # the file's 4,000 rows, those without a return NaN again
    assert written.file_rows == 4_000 and np.array_equal(written.rows, rows) and np.array_equal(written.labels, dense)


def test_classify_las_in_las_out(sample_las, tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    model, model_path = tiny_model
    out = tmp_path / "out.las"
    code = main(["classify", str(sample_las), "--model", str(model_path), "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    src, got = laspy.read(sample_las), laspy.read(out)
    assert len(got.points) == len(src.points) == 25408 and got.header.point_count == 25408
    for axis in "XYZ":  # the scaled integer coordinates, bit for bit
        np.testing.assert_array_equal(np.asarray(got[axis]), np.asarray(src[axis]), err_msg=axis)
    assert got.header.scales.tolist() == src.header.scales.tolist()
    assert got.header.offsets.tolist() == src.header.offsets.tolist()
    assert [type(v).__name__ for v in got.header.vlrs] == [type(v).__name__ for v in src.header.vlrs]
    codes = np.asarray(got.classification)
    assert set(np.unique(codes).tolist()) <= set(ASPRS_CODE_OF_CLASS)
    expected = model.predict(read_cloud(sample_las).points)
    np.testing.assert_array_equal(codes, np.array(ASPRS_CODE_OF_CLASS)[expected])
    np.testing.assert_array_equal(np.asarray(got.intensity), np.asarray(src.intensity))
    assert "25,408 points labelled" in capsys.readouterr().out


def test_classify_ply_out(tiny_model, tmp_path):
    model, model_path = tiny_model
    points = street_scene(3000, seed=5)[0] + [2445180.0, 604300.0, 1352.0]  # georeferenced
    np.save(tmp_path / "c.npy", points)
    assert main(["classify", str(tmp_path / "c.npy"), "--model", str(model_path), "--out", str(tmp_path / "o.ply"),
                 "--quiet"]) == 0
    cloud = read_ply(tmp_path / "o.ply")
    np.testing.assert_array_equal(cloud.points, points)  # the input float64 points, not the float32 ones
    np.testing.assert_array_equal(cloud.labels, model.predict(points))


def test_classify_moves_a_las_to_a_format_that_holds_its_codes_and_says_so(tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    model, model_path = tiny_model
    points = street_scene(4000, seed=6)[0] + [512000.0, 4400000.0, 100.0]
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [512000.0, 4400000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.write(tmp_path / "in.laz")
    labels = model.predict(read_cloud(tmp_path / "in.laz").points)
    assert (labels == 2).any()  # a pole: code 64, which format 1 cannot hold
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o.laz"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "point format 1 keeps classes in 5 bits" in err and "point format 6" in err
    got = laspy.read(tmp_path / "o.laz")
    assert got.header.point_format.id == 6 and np.array_equal(np.asarray(got.classification), np.array(ASPRS_CODE_OF_CLASS)[labels])
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o8.las"), "--point-format", "8", "--quiet"]) == 0
    assert laspy.read(tmp_path / "o8.las").header.point_format.id == 8
    assert main(["classify", str(tmp_path / "in.laz"), "--model", str(model_path), "--out", str(tmp_path / "o0.las"), "--point-format", "0", "--quiet"]) == 2
    assert "point format 0 keeps the classification in 5 bits" in capsys.readouterr().err
    assert not (tmp_path / "o0.las").exists()


def test_a_corrupt_laz_is_one_clear_error(tiny_model, tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    _, model_path = tiny_model
    header = laspy.LasHeader(point_format=3, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = street_scene(60_000, seed=7)[0].T
    las.write(tmp_path / "in.laz")
    data = (tmp_path / "in.laz").read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[: len(data) // 2])
    assert main(["classify", str(tmp_path / "cut.laz"), "--model", str(model_path), "--out", str(tmp_path / "o.laz"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cut.laz: LAZ truncated or corrupt: its chunk table lies at byte" in err and "Traceback" not in err
    assert not (tmp_path / "o.laz").exists()


@pytest.mark.parametrize(("out", "message"), [
    ("o.las", "LAS/LAZ output copies the points and header of a LAS/LAZ input, and c.npy is not one"),
    ("o.laz", "LAS/LAZ output"),
    ("o.txt", "the suffix must be .npy"),
])
def test_classify_refuses_an_output_it_cannot_write(tmp_path, capsys, out, message):
    np.save(tmp_path / "c.npy", np.zeros((10, 3)))
    # the model is never loaded: the bad --out is refused before any work
    code = main(["classify", str(tmp_path / "c.npy"), "--model", str(tmp_path / "none.slh"),
                 "--out", str(tmp_path / out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "none.slh" not in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npy"]


def test_a_malformed_input_is_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.pcd"
    bad.write_text("VERSION .7\nFIELDS x y z\n")
    points, labels = street_scene(5_000, seed=3)
    save_model(StackedLSHClassifier(bits=2, folds=2).fit(points, labels), tmp_path / "m.slh")
    code = main(["classify", "--model", str(tmp_path / "m.slh"), str(bad), "--out", str(tmp_path / "o.npy"), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.pcd" in err and "Traceback" not in err


def test_a_missing_model_is_one_clear_error(tmp_path, capsys):
    np.save(tmp_path / "c.npy", np.zeros((10, 3)))
    assert main(["classify", "--model", str(tmp_path / "none.slh"), str(tmp_path / "c.npy"), "--quiet"]) == 2
    assert "none.slh" in capsys.readouterr().err
