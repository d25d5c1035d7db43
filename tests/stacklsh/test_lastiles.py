"""LAS/LAZ files of any size in tiles with a halo: labelled as the whole cloud, and tiles to train on."""

import numpy as np
import pytest

from stacklsh.io import CloudFormatError
from stacklsh.io.lastiles import LasTiles, classify_las
from stacklsh.synthetic import street_scene

laspy = pytest.importorskip("laspy")


@pytest.fixture
def model(tiled_model):
    return tiled_model


@pytest.fixture
def scene(utm_scene):
    return utm_scene


def _las(path, points, *, point_format=3, version="1.2", evlr=False):
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales, header.offsets = [0.01, 0.01, 0.01], [512_000.0, 4_400_000.0, 0.0]
    header.vlrs.append(laspy.VLR(user_id="stacklsh-test", record_id=7, description="kept", record_data=b"vlr bytes"))
    if evlr:
        from laspy.vlrs.vlrlist import VLRList

        header.evlrs = VLRList([laspy.VLR(user_id="stacklsh-test", record_id=8, description="ev", record_data=b"evlr bytes")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(len(points)) % 65_000
    las.classification = np.full(len(points), 1, np.uint8)
    las.write(path)
    return laspy.read(path)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_a_las_file_in_chunks_and_tiles_keeps_every_record_and_header(model, scene, tmp_path, suffix):
    src = _las(tmp_path / f"in{suffix}", scene)
    summary = classify_las(model, tmp_path / f"in{suffix}", tmp_path / f"out{suffix}", tile_points=2_000, chunk_points=3_000)
    got = laspy.read(tmp_path / f"out{suffix}")
    assert summary.points == len(scene) and summary.tiles > 4
    codes = model.classes_table().codes_of(model.predict(scene))
    assert np.array_equal(np.asarray(got.classification), codes)
    # pole (64) does not fit point format 3's 5 bits: the file moved to 7, which carries its fields
    assert summary.moved_from == 3 and got.header.point_format.id == 7 == summary.point_format
    for dim in ("X", "Y", "Z", "intensity", "return_number", "gps_time", "red"):
        assert np.array_equal(np.asarray(got[dim]), np.asarray(src[dim])), dim
    assert np.allclose(got.header.scales, src.header.scales) and np.allclose(got.header.offsets, src.header.offsets)
    assert [(v.user_id, v.record_id, v.record_data) for v in got.header.vlrs if v.user_id == "stacklsh-test"] == [("stacklsh-test", 7, b"vlr bytes")]
    assert got.header.point_count == len(scene)


def test_a_format_that_holds_the_codes_is_kept_and_evlrs_too(model, scene, tmp_path):
    _las(tmp_path / "in.las", scene, point_format=6, version="1.4", evlr=True)
    summary = classify_las(model, tmp_path / "in.las", tmp_path / "out.las", chunk_points=7_000)
    got = laspy.read(tmp_path / "out.las")
    assert summary.moved_from is None and got.header.point_format.id == 6
    assert [(v.record_id, v.record_data) for v in got.evlrs] == [(8, b"evlr bytes")]


def test_labels_out_and_the_point_format_asked_for(model, scene, tmp_path):
    _las(tmp_path / "in.las", scene)
    classify_las(model, tmp_path / "in.las", tmp_path / "labels.npy", tile_points=5_000)
    assert np.array_equal(np.load(tmp_path / "labels.npy"), model.predict(scene))
    assert classify_las(model, tmp_path / "in.las", tmp_path / "o.las", point_format=8).point_format == 8
    with pytest.raises(ValueError, match="point format 2 keeps the classification in 5 bits"):
        classify_las(model, tmp_path / "in.las", tmp_path / "o2.las", point_format=2)
    assert not (tmp_path / "o2.las").exists()


def test_a_corrupt_laz_chunk_is_named_and_nothing_is_written(model, tmp_path):
    points, _ = street_scene(120_000, seed=3)
    _las(tmp_path / "in.laz", points)
    data = bytearray((tmp_path / "in.laz").read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4000] = bytes(b ^ 0xFF for b in data[middle : middle + 4000])
    (tmp_path / "bad.laz").write_bytes(bytes(data))
    with pytest.raises(CloudFormatError, match=r"^bad\.laz: cannot decompress the LAZ points [\d,]+ to [\d,]+"):
        classify_las(model, tmp_path / "bad.laz", tmp_path / "out.laz", chunk_points=50_000)
    assert not (tmp_path / "out.laz").exists()
    (tmp_path / "cut.laz").write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(CloudFormatError, match=r"^cut\.laz: "):
        classify_las(model, tmp_path / "cut.laz", tmp_path / "out.laz")


def test_training_tiles_give_every_point_to_one_core_with_its_neighbourhood(tmp_path):
    points, _ = street_scene(30_000, seed=4)
    points = np.round(points * 100.0) / 100.0 + np.array([512_000.0, 4_400_000.0, 0.0])
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.01] * 3, [512_000.0, 4_400_000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    codes = np.random.default_rng(0).choice([1, 2, 6, 64], len(points)).astype(np.uint8)
    las.classification = codes
    las.write(tmp_path / "in.laz")
    with LasTiles(tmp_path / "in.laz", halo=6.0, tile_points=4_000, chunk_points=7_000, work_dir=tmp_path) as tiles:
        cores, halo_points = [], 0
        for xyz, tile_codes, core in tiles:
            assert xyz.dtype == np.float64 and len(xyz) == len(tile_codes) == len(core)
            cores.append((xyz[core], tile_codes[core]))
            halo_points += int((~core).sum())
        assert len(tiles) > 4 and halo_points > 0
        again = sum(len(xyz) for xyz, _, _ in tiles)  # a second pass reads the same tiles
    assert not any(p.name.startswith("stacklsh-tiles-") for p in tmp_path.iterdir())
    core_xyz = np.vstack([xyz for xyz, _ in cores])
    core_codes = np.concatenate([c for _, c in cores])
    assert len(core_xyz) == len(points) and again == len(points) + halo_points  # each point in one core
    centimetres = lambda xyz: np.rint((xyz - header.offsets) * 100.0).astype(np.int64)  # noqa: E731
    order, expected = np.lexsort(centimetres(core_xyz).T[::-1]), np.lexsort(centimetres(points).T[::-1])
    assert np.array_equal(centimetres(core_xyz)[order], centimetres(points)[expected])
    assert np.array_equal(core_codes[order], codes[expected])


def test_a_withheld_point_reads_as_no_code_in_tiles_and_whole(tmp_path):
    from stacklsh.classes import WITHHELD
    from stacklsh.io import read_las

    points, _ = street_scene(6_000, seed=6)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [512_000.0, 4_400_000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = (points + header.offsets).T
    las.classification = np.full(len(points), 6, np.uint8)
    withheld = np.arange(len(points)) % 5 == 0
    las.withheld = withheld.astype(np.uint8)
    las.write(tmp_path / "in.las")
    assert np.array_equal(read_las(tmp_path / "in.las").labels, np.where(withheld, WITHHELD, 6))
    with LasTiles(tmp_path / "in.las", halo=3.0, tile_points=1_500, chunk_points=2_000) as tiles:
        assert len(tiles) > 2
        core_codes = np.concatenate([codes[core] for _, codes, core in tiles])
    assert np.array_equal(np.sort(core_codes), np.sort(np.where(withheld, WITHHELD, 6)))


def test_a_model_with_attributes_labels_a_las_file_in_tiles_as_the_whole_cloud(tmp_path):
    from stacklsh.attributes import rank_references
    from stacklsh.stacked import StackedLSH

    points, labels = street_scene(12_000, seed=3)
    rng = np.random.default_rng(3)
    intensity = (np.array([50_000, 9_000, 20_000, 5_000, 30_000])[labels] + rng.integers(0, 4_000, len(labels))).astype(np.uint16)
    model = StackedLSH(bits=4, folds=3, features="compact", C=0.001, attributes=("intensity",)).fit(points, labels, fields={"intensity": intensity})
    points = np.round(points * 100.0) / 100.0 + np.array([512_000.0, 4_400_000.0, 0.0])
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [512_000.0, 4_400_000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = intensity
    las.write(tmp_path / "in.laz")
    fields = {"intensity": intensity}
    summary = classify_las(model, tmp_path / "in.laz", tmp_path / "out.npy", tile_points=3_000, chunk_points=5_000)
    assert summary.tiles > 2
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), model.predict(points, fields=fields))
    # the tiles to train on carry the field, and the whole file's references
    with LasTiles(tmp_path / "in.laz", halo=6.0, tile_points=3_000, chunk_points=5_000, work_dir=tmp_path, attributes=("intensity",)) as tiles:
        np.testing.assert_array_equal(tiles.reference["intensity"], rank_references(fields, ("intensity",))["intensity"])
        key = lambda xyz: [tuple(c) for c in np.rint((xyz - header.offsets) * 100.0).astype(np.int64).tolist()]  # noqa: E731
        of_point = {}
        for k, v in zip(key(points), intensity.tolist(), strict=True):
            of_point.setdefault(k, set()).add(v)  # points on one centimetre may differ
        xyz, _, _ = tiles.tile(1)
        got = tiles.fields(1)["intensity"]
        assert len(got) == len(xyz) and all(v in of_point[k] for k, v in zip(key(xyz), got.tolist(), strict=True))
    # a point format without a field the model reads is refused before any work, naming it
    colour = StackedLSH(bits=4, folds=3, features="compact", attributes=("colour",))
    rgb = {c: rng.integers(0, 256, len(labels)) for c in ("red", "green", "blue")}
    colour.fit(points, labels, fields=rgb)
    with pytest.raises(ValueError, match="in.laz: .*attributes colour and point format 1 has no red, green, blue"):
        classify_las(colour, tmp_path / "in.laz", tmp_path / "out2.npy")


def test_a_small_file_is_one_tile_unless_it_spans_more_than_a_root_can():
    from stacklsh.io.lastiles import _MAX_SPAN_CELLS, _root_cells

    # a tile that crosses the default roots' 512 m lattice is still one square
    cells = np.array([[63, 10], [64, 10], [70, 12]])
    root = _root_cells(cells, 1_000, 400_000)
    assert root >= 128 and len(np.unique(np.floor_divide(cells, root), axis=0)) == 1
    assert _root_cells(cells, 500_000, 400_000) == 64  # too many points: split as always
    # cells on both sides of zero, or far apart, fit no root that small: the default roots
    assert _root_cells(np.array([[-1, 0], [0, 0]]), 10, 400_000) == 64
    assert _root_cells(np.array([[0, 0], [5 * _MAX_SPAN_CELLS, 0]]), 10, 400_000) == 64
    assert _root_cells(np.array([[-(2**30), 0], [2**30 - 1, 0]]), 10, 400_000) == 64
    # a narrow file across a boundary of a large power of two: one square, however large
    far = np.array([[(1 << 20) - 3, 5], [(1 << 20) + 2, 5]])
    root = _root_cells(far, 10, 400_000)
    assert root > 1 << 20 and len(np.unique(np.floor_divide(far, root), axis=0)) == 1
