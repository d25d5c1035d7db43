"""A survey of adjacent LAS tiles labelled as one cloud on a local Dask cluster: no seams, resumable, one CRS."""

import json

import numpy as np
import pytest

from stacklsh.synthetic import street_scene
from trainer.survey import MANIFEST, classify_survey, halo_sources, survey_tiles

laspy = pytest.importorskip("laspy")
pytest.importorskip("dask.distributed")

#: the x edges of the tiles cut from the street (41 m long): narrower than the model's reach
X_EDGES = (-1.0, 8.0, 16.0, 24.0, 32.0, 42.0)


def _write_tile(path, points, *, crs: bytes | None = b"EPSG:26910", intensity=None):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [0.001, 0.001, 0.001], [512_000.0, 4_400_000.0, 0.0]
    if crs is not None:
        header.vlrs.append(laspy.VLR(user_id="LASF_Projection", record_id=2112, description="WKT", record_data=crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(len(points)) % 60_000 if intensity is None else intensity
    las.write(path)


@pytest.fixture(scope="module")
def survey(tmp_path_factory, tiled_model):
    """The street cut into tiles along x, each its own file; the merged cloud as the tiles read
    back (on the files' 1 mm grid), in survey order; the model saved."""
    from stacklsh.snapshot import save_model

    root = tmp_path_factory.mktemp("survey")
    points, _ = street_scene(20_000, seed=2)
    points = points.astype(np.float64) + np.array([512_000.0, 4_400_000.0, 200.0])
    tiles = root / "tiles"
    tiles.mkdir()
    for i, (lo, hi) in enumerate(zip(X_EDGES, X_EDGES[1:], strict=False)):
        inside = (points[:, 0] - 512_000.0 >= lo) & (points[:, 0] - 512_000.0 < hi)
        _write_tile(tiles / f"tile_{i}.las", points[inside])
    merged = np.concatenate([laspy.read(tiles / f"tile_{i}.las").xyz for i in range(len(X_EDGES) - 1)])
    model_path = root / "model.slh"
    save_model(tiled_model, model_path)
    return root, tiles, merged, model_path


def _labels_of(folder, n_tiles, model):
    table = model.classes_table()
    return np.concatenate([np.asarray(laspy.read(folder / f"tile_{i}.las").classification) for i in range(n_tiles)]), table


def _copy_of(tiles, folder):
    """A copy of the survey's tiles in ``folder``, to change."""
    folder.mkdir()
    for f in sorted(tiles.iterdir()):
        (folder / f.name).write_bytes(f.read_bytes())
    return folder


def test_a_survey_is_labelled_as_its_merged_cloud_at_the_tile_edges_too(survey, tiled_model, tmp_path):
    root, tiles, merged, model_path = survey
    from stacklsh.snapshot import load_model

    model = load_model(model_path, estimator=False)
    assert model.reach > 8.0  # every tile's halo reaches past its neighbours: the halos matter
    summary = classify_survey(model_path, [tiles], tmp_path / "out", workers=2, progress=False)
    n = len(X_EDGES) - 1
    assert (summary.tiles, summary.labelled, summary.skipped, summary.points) == (n, n, 0, len(merged)) and summary.halo_points > 0
    got, table = _labels_of(tmp_path / "out", n, model)
    want = table.codes_of(model.predict(merged))
    assert np.array_equal(got, want)
    # each tile labelled alone differs at its edges: that is the seam the halos close
    alone = np.concatenate([table.codes_of(model.predict(laspy.read(tiles / f"tile_{i}.las").xyz)) for i in range(n)])
    assert (alone != want).sum() > 50
    # the outputs keep the inputs' records: coordinates and intensity unchanged
    first_in, first_out = laspy.read(tiles / "tile_0.las"), laspy.read(tmp_path / "out" / "tile_0.las")
    assert np.array_equal(first_in.X, first_out.X) and np.array_equal(first_in.intensity, first_out.intensity)


def test_a_rerun_skips_the_tiles_done_and_redoes_a_changed_one_and_its_neighbours(survey, tmp_path):
    root, tiles, merged, model_path = survey
    copy = _copy_of(tiles, tmp_path / "tiles")
    out = tmp_path / "out"
    first = classify_survey(model_path, [copy], out, workers=1, progress=False)
    manifest = json.loads((out / MANIFEST).read_text())
    assert first.labelled == 5 and sorted(manifest["tiles"]) == [f"tile_{i}.las" for i in range(5)]
    written = {i: (out / f"tile_{i}.las").stat().st_mtime_ns for i in range(5)}
    again = classify_survey(model_path, [copy], out, workers=1, progress=False)
    assert (again.labelled, again.skipped) == (0, 5)
    assert {i: (out / f"tile_{i}.las").stat().st_mtime_ns for i in range(5)} == written
    # tile 4 changed: it and the tiles whose halo reads it are labelled again, the rest kept
    tile_sets = halo_sources(survey_tiles([copy]), 1e9)
    assert len(tile_sets) == 5
    data = laspy.read(copy / "tile_4.las")
    data.z = data.z + 0.5
    data.write(copy / "tile_4.las")
    from stacklsh.snapshot import load_model

    reach = load_model(model_path, estimator=False).reach
    readers = {i for i, sources in enumerate(halo_sources(survey_tiles([copy]), reach)) if 4 in sources} | {4}
    third = classify_survey(model_path, [copy], out, workers=1, progress=False)
    assert third.labelled == len(readers) < 5
    kept = set(range(5)) - readers
    assert all((out / f"tile_{i}.las").stat().st_mtime_ns == written[i] for i in kept)


def test_tiles_of_different_crs_are_refused_naming_them(tmp_path, survey):
    root, tiles, merged, model_path = survey
    a, b = tmp_path / "a", tmp_path / "b"
    points, _ = street_scene(2_000, seed=4)
    points = points.astype(np.float64) + np.array([512_000.0, 4_400_000.0, 200.0])
    _write_tile(tmp_path / "one.las", points, crs=b"EPSG:26910")
    _write_tile(tmp_path / "two.las", points + 50.0, crs=b"EPSG:2154")
    with pytest.raises(ValueError, match="not in one coordinate reference system.*one.las.*two.las"):
        survey_tiles([tmp_path / "one.las", tmp_path / "two.las"])
    with pytest.raises(ValueError, match="holds input tiles"):
        classify_survey(model_path, [tiles], tiles, progress=False)
    for d in (a, b):
        d.mkdir()
    (a / "t.las").write_bytes((tmp_path / "one.las").read_bytes())
    (b / "t.las").write_bytes((tmp_path / "one.las").read_bytes())
    with pytest.raises(ValueError, match="two tiles are named t.las"):
        survey_tiles([a, b])


def test_the_command_labels_a_folder_as_a_survey_and_says_what_it_did(survey, tmp_path, capsys):
    from cli.main import main

    root, tiles, merged, model_path = survey
    out = tmp_path / "labelled"
    assert main(["classify", str(tiles), "--model", str(model_path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    said = capsys.readouterr().out
    assert f"5 tiles: 5 labelled ({len(merged):,} points" in said and "on 1 Dask worker;" in said and MANIFEST in said
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == sorted([MANIFEST, *(f"tile_{i}.las" for i in range(5))])
    assert main(["classify", str(tiles), "--model", str(model_path), "--out", str(tmp_path / "x.las"), "--quiet"]) == 2
    assert "a survey is written to a folder" in capsys.readouterr().err
    assert main(["classify", str(tiles / "tile_0.las"), "--model", str(model_path), "--out", str(tmp_path / "y.las"), "--workers", "2", "--quiet"]) == 2
    assert "--workers is for a survey" in capsys.readouterr().err


def test_a_task_run_again_after_its_tile_was_written_writes_nothing(survey, tmp_path):
    from trainer.survey import file_digest, label_tile

    root, tiles, merged, model_path = survey
    listed = survey_tiles([tiles])
    digest = file_digest(model_path)
    first = label_tile(str(model_path), listed[0], listed[1:2], str(tmp_path), None, tile_points=1_000_000, model_digest=digest)
    written = (tmp_path / listed[0].name).stat().st_mtime_ns
    again = label_tile(str(model_path), listed[0], listed[1:2], str(tmp_path), None, tile_points=1_000_000, model_digest=digest)
    assert (first["written_before"], again["written_before"]) == (False, True) and again["points"] == first["points"]
    assert (tmp_path / listed[0].name).stat().st_mtime_ns == written
    # another model: labelled and written again
    third = label_tile(str(model_path), listed[0], listed[1:2], str(tmp_path), None, tile_points=1_000_000, model_digest="another")
    assert third["written_before"] is False and (tmp_path / listed[0].name).stat().st_mtime_ns != written


def test_tiles_of_different_point_formats_scales_and_offsets_are_one_survey(survey, tmp_path):
    """A survey's tiles need one CRS, not one record layout: formats 1, 3, 6 and 8 (LAS 1.2
    and 1.4), 1 mm to 1 cm grids, offsets of their own; the halos read each as it is."""
    from stacklsh.snapshot import load_model

    root, tiles, merged, model_path = survey
    layouts = [(1, "1.2", 0.001, (512_000.0, 4_400_000.0, 0.0)), (3, "1.2", 0.01, (511_000.0, 4_399_000.0, 100.0)),
               (6, "1.4", 0.0025, (512_010.0, 4_400_020.0, 200.0)), (8, "1.4", 0.005, (0.0, 0.0, 0.0)), (1, "1.2", 0.002, (512_040.0, 4_400_000.0, 0.0))]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for i, (fmt, version, scale, offset) in enumerate(layouts):
        source = laspy.read(tiles / f"tile_{i}.las")
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.scales, header.offsets = [scale] * 3, list(offset)
        header.vlrs.append(laspy.VLR(user_id="LASF_Projection", record_id=2112, description="WKT", record_data=b"EPSG:26910"))
        las = laspy.LasData(header)
        las.x, las.y, las.z = source.x, source.y, source.z
        las.write(mixed / f"tile_{i}.las")
    model = load_model(model_path, estimator=False)
    summary = classify_survey(model_path, [mixed], tmp_path / "out", workers=2, progress=False)
    assert summary.labelled == 5 and summary.halo_points > 0
    # the merged cloud: the tiles as their own grids hold them
    want = model.classes_table().codes_of(model.predict(np.concatenate([laspy.read(mixed / f"tile_{i}.las").xyz for i in range(5)])))
    got, _ = _labels_of(tmp_path / "out", 5, model)
    assert np.array_equal(got, want)
    # each output keeps its tile's fields: its point format, or the LAS 1.4 one with the same fields where a code needs more than 5 bits
    same_fields = {1: {1, 6}, 3: {3, 7}, 6: {6}, 8: {8}}
    assert all(laspy.read(tmp_path / "out" / f"tile_{i}.las").header.point_format.id in same_fields[fmt] for i, (fmt, *_) in enumerate(layouts))


def test_a_tile_whose_header_bounds_lie_is_refused_naming_it(survey, tmp_path):
    import struct

    root, tiles, merged, model_path = survey
    copy = _copy_of(tiles, tmp_path / "tiles")
    raw = bytearray((copy / "tile_2.las").read_bytes())
    max_x = struct.unpack_from("<d", raw, 179)[0]  # the LAS header's max x
    struct.pack_into("<d", raw, 179, max_x - 3.0)
    (copy / "tile_2.las").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="tile_2.las: its points reach past the x-y bounds its header gives"):
        classify_survey(model_path, [copy], tmp_path / "out", workers=1, progress=False)


@pytest.mark.parametrize("final_rows", [None, 500])
def test_training_on_a_survey_on_dask_learns_the_model_of_its_merged_cloud(tmp_path, monkeypatch, final_rows):
    """`stacklsh train DIR --workers 2`: each tile's features with the halo of the tiles beside,
    computed on the workers, the learners fitted from what they send; against `stacklsh train`
    of the merged file in one process (one cloud, every labelled point kept: no row sampling).
    With a bound on the final classifier's rows a class that every class passes, the workers
    send the moments of their context rows and the rows it solves on alone."""
    import stacklsh.fitting
    from stacklsh.snapshot import load_model
    from trainer.train import train_files

    if final_rows is not None:
        monkeypatch.setattr(stacklsh.fitting, "FINAL_CLASS_ROWS", final_rows)

    points, labels = street_scene(12_000, seed=5)
    points = points.astype(np.float64) + np.array([512_000.0, 4_400_000.0, 200.0])
    codes = np.array([2, 5, 6, 14, 17], np.uint8)[labels]
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    for i, (lo, hi) in enumerate(zip(X_EDGES, X_EDGES[1:], strict=False)):
        inside = (points[:, 0] - 512_000.0 >= lo) & (points[:, 0] - 512_000.0 < hi)
        _write_tile(tiles / f"tile_{i}.las", points[inside])
        las = laspy.read(tiles / f"tile_{i}.las")
        las.classification = codes[inside]
        las.write(tiles / f"tile_{i}.las")
    parts = [laspy.read(tiles / f"tile_{i}.las") for i in range(len(X_EDGES) - 1)]
    merged = laspy.LasData(parts[0].header)
    merged.points = laspy.ScaleAwarePointRecord(np.concatenate([p.points.array for p in parts]), parts[0].header.point_format, parts[0].header.scales, parts[0].header.offsets)
    merged.write(tmp_path / "merged.las")
    options = {"bits": 4, "max_points": None, "progress": False}
    on_dask = train_files([tiles], tmp_path / "dask.slh", workers=2, **options)
    whole = train_files([tmp_path / "merged.las"], tmp_path / "whole.slh", **options)
    assert on_dask["points_learned"] == whole["points_learned"] == len(points)
    a, b = load_model(tmp_path / "dask.slh", estimator=False), load_model(tmp_path / "whole.slh", estimator=False)
    assert a.scale_ == b.scale_ and np.allclose(a.feature_mean_, b.feature_mean_, rtol=1e-4, atol=1e-5)
    assert a.attributes == b.attributes == ("intensity",)  # ranked against the survey's sample, as in the merged file
    xyz, fields = merged.xyz, {"intensity": np.asarray(merged.intensity, np.float64)}
    agree = (a.predict(xyz, fields=fields) == b.predict(xyz, fields=fields)).mean()
    assert agree > 0.99, agree
