"""A survey: a folder of adjacent LAS/LAZ tiles labelled as one cloud, tile by tile, on Dask.

Each tile is one task: the one-file path (:func:`stacklsh.io.lastiles.classify_las`, in its
bounded memory), with the points of every tile whose x-y bounds come within the model's reach
of its own that lie within that reach (the halo) read beside its own, each at its row in the
merged cloud. Every feature and every context of a point reads only points within the reach
(the lattice of :mod:`stacklsh.features`), so each point gets the label that one merged cloud
of all the tiles would give it, at the tiles' edges too. The tile's output is the input LAS
kept whole with its classification set (:func:`stacklsh.io.write_las`), written atomically
under the output folder with the input's name.

A model that ranks a per-point attribute (intensity) ranks it against a sample of the whole
survey, taken as one merged cloud of the tiles in survey order would take it (every
:func:`~stacklsh.attributes.rank_step`-th point), so the labels are the merged cloud's then
too.

The run is resumable: the manifest (:data:`MANIFEST`, in the output folder) records each tile
written, with the size and modification time of its input and of every tile its halo came
from, and the model's digest. A rerun skips a tile whose record still holds and whose output
is there; a tile changed since, or beside one that changed, is labelled again.

The tasks run on a Dask cluster (``dask.distributed``): by default a local one of a worker a
core, one thread each, or the running cluster at ``scheduler``, whose workers must read the
tiles, the model and the output folder at the same paths. A worker lost mid-run costs only
its tasks, which Dask runs again elsewhere; every tile's output is replaced whole or not at
all, and a task run again after its tile was written (its worker lost before its answer came)
finds the tile's record (:data:`TILE_RECORDS`) and writes nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from stacklsh.attributes import RANKED_FIELDS, fields_read, rank_step
from stacklsh.classes import UNLABELLED
from stacklsh.fitting import CloudPart, CloudsFit, cloud_part, context_part, context_rows_of, merge_parts, start_fit
from stacklsh.io import atomic_writer
from stacklsh.io.las import LasChunks, las_codes
from stacklsh.io.lastiles import TILE_POINTS, LasTiles, classify_las
from stacklsh.sampling import ENCODING_POINTS, sample_limit, thinning_limits

#: The suffixes of a survey's tiles.
SURVEY_SUFFIXES = (".las", ".laz")

#: The manifest of a survey's output folder.
MANIFEST = "stacklsh-survey.json"
MANIFEST_VERSION = 1


@dataclass(frozen=True)
class SurveyTile:
    """One input tile: its path, name (the output's), points, x-y bounds from its header,
    size and modification time (its identity for the manifest), the fingerprint of its CRS
    (its LASF_Projection VLRs) and the index of its first point in the merged cloud."""

    path: str
    name: str
    points: int
    bounds: tuple[float, float, float, float]
    size: int
    mtime_ns: int
    crs: str
    first: int

    def identity(self) -> list[int]:
        return [self.size, self.mtime_ns]


def _crs_fingerprint(header) -> str:
    """A digest of the LASF_Projection VLRs (GeoTIFF keys or WKT) of a LAS header: equal for
    tiles of one CRS; "" for a tile that names none."""
    digest = hashlib.sha256()
    found = False
    for vlr in [*header.vlrs, *(getattr(header, "evlrs", None) or [])]:
        if getattr(vlr, "user_id", "").rstrip("\0") == "LASF_Projection":
            found = True
            digest.update(f"{vlr.record_id}:".encode() + bytes(vlr.record_data_bytes()))
    return digest.hexdigest()[:16] if found else ""


def survey_tiles(inputs) -> list[SurveyTile]:
    """The tiles named by ``inputs`` (LAS/LAZ files, and folders: every LAS/LAZ file directly
    in them), sorted by path, from their headers alone. ValueError naming the fault: no tile,
    two tiles of one name (their outputs would collide), or tiles of different CRS."""
    paths: list[Path] = []
    for arg in inputs:
        path = Path(arg)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in SURVEY_SUFFIXES and not p.name.startswith("."))
            if not found:
                raise ValueError(f"{path}: no LAS/LAZ tile in this folder")
            paths.extend(found)
        elif path.is_file():
            if path.suffix.lower() not in SURVEY_SUFFIXES:
                raise ValueError(f"{path.name}: a survey is LAS/LAZ tiles, and this is not one")
            paths.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    paths = sorted(set(p.resolve() for p in paths))
    if not paths:
        raise ValueError("no tile given")
    names: dict[str, Path] = {}
    tiles, first = [], 0
    for path in paths:
        if path.name in names:
            raise ValueError(f"two tiles are named {path.name} ({names[path.name]} and {path}): their outputs would be one file")
        names[path.name] = path
        with LasChunks(path) as chunks:
            h = chunks.header
            stat = path.stat()
            tiles.append(SurveyTile(str(path), path.name, chunks.point_count, (float(h.mins[0]), float(h.mins[1]), float(h.maxs[0]), float(h.maxs[1])),
                                    stat.st_size, stat.st_mtime_ns, _crs_fingerprint(h), first))
            first += chunks.point_count
    crs = {t.crs for t in tiles}
    if len(crs) > 1:
        by = {c: next(t.name for t in tiles if t.crs == c) for c in crs}
        told = ", ".join(f"{name} {'has no CRS' if not c else 'CRS ' + c}" for c, name in sorted(by.items(), key=lambda kv: kv[1]))
        raise ValueError(f"the tiles are not in one coordinate reference system ({told}): a survey's halos need one; label them as separate surveys")
    return tiles


def halo_sources(tiles: list[SurveyTile], reach: float) -> list[list[int]]:
    """For each tile, the other tiles whose x-y bounds come within ``reach`` of its own."""
    out = []
    for i, t in enumerate(tiles):
        x0, y0, x1, y1 = t.bounds
        out.append([j for j, o in enumerate(tiles) if j != i and o.bounds[0] <= x1 + reach and o.bounds[2] >= x0 - reach
                    and o.bounds[1] <= y1 + reach and o.bounds[3] >= y0 - reach])
    return out


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (a model's, for the manifest)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


_MODELS: dict[tuple, object] = {}


def _model(path: str):
    """The model at ``path``, loaded once a process (a worker runs many tiles)."""
    from stacklsh.snapshot import load_model

    stat = os.stat(path)
    key = (path, stat.st_size, stat.st_mtime_ns)
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = load_model(path, estimator=False)
    return _MODELS[key]


def rank_sample(tile: SurveyTile, fields: tuple[str, ...], step: int) -> dict[str, np.ndarray]:
    """The values of the ranked ``fields`` at the merged cloud's indices that are multiples of
    ``step`` (:func:`stacklsh.attributes.rank_references`), from one tile, read chunk by chunk."""
    values = {name: [] for name in fields}
    with LasChunks(tile.path) as chunks:
        for start, points in chunks:
            for name in fields:
                values[name].append(np.asarray(points[name], np.float64)[(-(tile.first + start)) % step :: step])
    return {name: np.concatenate(v) for name, v in values.items()}


def _use_threads(threads: int | None) -> None:
    """numba's threads in this worker: its share of the cores of a local cluster (None: as set)."""
    if threads:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


#: The folder, in a survey's output folder, of each tile's record of its output, written once the output is
TILE_RECORDS = ".stacklsh-tiles"


def label_tile(model_path: str, tile: SurveyTile, sources: list[SurveyTile], out_dir: str, reference: dict | None, *, tile_points: int,
               threads: int | None = None, model_digest: str = "") -> dict:
    """Label one tile with its halo from ``sources`` and write its output; what was done.

    A task run again (Dask reschedules the tasks of a worker lost after it wrote a tile and
    before its answer came) finds the tile's record, written after its output, and writes
    nothing: a tile is written once."""
    t0 = time.perf_counter()
    record_path = Path(out_dir) / TILE_RECORDS / f"{tile.name}.json"
    want = {**_record(tile, sources), "model": model_digest}
    with contextlib.suppress(OSError, ValueError):
        done = json.loads(record_path.read_text())
        if {k: done.get(k) for k in want} == want and (Path(out_dir) / tile.name).stat().st_size == done.get("output_size"):
            return {**done["summary"], "written_before": True}
    _use_threads(threads)
    model = _model(model_path)
    out = Path(out_dir) / tile.name
    # the one-file path, in its bounded memory, with the points of the tiles beside as halo
    done = classify_las(model, tile.path, out, tile_points=tile_points, halo_from=[(s.path, s.first - tile.first) for s in sources], reference=reference)
    summary = {"name": tile.name, "points": done.points, "halo_points": done.halo_points, "seconds": time.perf_counter() - t0,
               "output_size": out.stat().st_size}
    with atomic_writer(record_path) as f:
        f.write(json.dumps({**want, "output_size": summary["output_size"], "summary": summary}).encode())
    return {**summary, "written_before": False}


def read_manifest(out_dir: Path) -> dict:
    """The manifest of ``out_dir`` (an empty one where there is none or it cannot be read)."""
    try:
        doc = json.loads((out_dir / MANIFEST).read_text())
    except (OSError, ValueError):
        return {"version": MANIFEST_VERSION, "model": None, "tiles": {}}
    if not isinstance(doc, dict) or doc.get("version") != MANIFEST_VERSION or not isinstance(doc.get("tiles"), dict):
        return {"version": MANIFEST_VERSION, "model": None, "tiles": {}}
    return doc


def _record(tile: SurveyTile, sources: list[SurveyTile]) -> dict:
    return {"input": tile.identity(), "halo_from": {s.name: s.identity() for s in sources}}


def is_done(manifest: dict, model_digest: str, tile: SurveyTile, sources: list[SurveyTile], out_dir: Path) -> bool:
    """Whether the manifest holds ``tile`` as written, from the same model, input and halo
    tiles, and its output is there at the size written."""
    entry = manifest["tiles"].get(tile.name)
    if manifest.get("model") != model_digest or not isinstance(entry, dict):
        return False
    out = out_dir / tile.name
    want = _record(tile, sources)
    return entry.get("input") == want["input"] and entry.get("halo_from") == want["halo_from"] and out.is_file() and out.stat().st_size == entry.get("output_size")


def write_manifest(out_dir: Path, manifest: dict) -> None:
    with atomic_writer(out_dir / MANIFEST) as f:
        f.write(json.dumps(manifest, indent=1, sort_keys=True).encode())


@dataclass
class SurveySummary:
    """What :func:`classify_survey` did."""

    tiles: int
    labelled: int
    skipped: int
    points: int
    halo_points: int
    seconds: float
    workers: int
    written_before: int = 0  # tasks that found their tile written (by a worker lost, or a run interrupted, after writing it)

    def to_doc(self) -> dict:
        return asdict(self)


def survey_reference(client, tiles: list[SurveyTile], fields: tuple[str, ...]) -> dict | None:
    """The merged cloud's rank references of the ranked ``fields`` (None without one), a part
    from each tile on the cluster of ``client``."""
    ranked = tuple(name for name in fields if name in RANKED_FIELDS)
    if not ranked:
        return None
    step = rank_step(sum(t.points for t in tiles))
    parts = client.gather(client.map(rank_sample, tiles, fields=ranked, step=step, pure=False))
    return {name: np.sort(np.concatenate([p[name] for p in parts])) for name in ranked}


def _threads_per_worker(client, cluster) -> int | None:
    """numba's threads a worker of a local cluster takes (None on a cluster we did not start)."""
    return max(1, (os.cpu_count() or 1) // max(1, len(client.scheduler_info()["workers"]))) if cluster is not None else None


def _client(scheduler: str | None, workers: int | None):
    """A Dask client: of the cluster at ``scheduler``, else of a new local cluster of
    ``workers`` processes (default: a core each), one thread each; the cluster to close (None
    for one we did not start)."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=30), None
        except OSError as exc:
            raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40)
    return Client(cluster), cluster


def classify_survey(model_path, inputs, out_dir, *, scheduler: str | None = None, workers: int | None = None, tile_points: int | None = None,
                    progress: bool = True) -> SurveySummary:
    """Label the survey of ``inputs`` (see :func:`survey_tiles`) with the model at
    ``model_path``, one output tile a tile under ``out_dir`` (created), on Dask (see the module
    notes); tiles the manifest holds as done are skipped."""
    from tqdm import tqdm

    from stacklsh.snapshot import load_model

    t0 = time.perf_counter()
    model_path = str(Path(model_path).resolve())
    model = load_model(model_path, estimator=False)
    tiles = survey_tiles(inputs)
    out = Path(out_dir).resolve()
    if any(Path(t.path).parent == out for t in tiles):
        raise ValueError(f"--out {out_dir} holds input tiles: the outputs would replace them; give another folder")
    out.mkdir(parents=True, exist_ok=True)
    fields = fields_read(model.attributes)
    if fields:
        with LasChunks(tiles[0].path) as chunks:
            missing = [name for name in fields if name not in set(chunks.header.point_format.dimension_names)]
        if missing:
            raise ValueError(f"{tiles[0].name}: the model learned from the attributes {', '.join(model.attributes)} and the tile has no {', '.join(missing)}")
    sources = [[tiles[j] for j in js] for js in halo_sources(tiles, model.reach)]
    digest = file_digest(model_path)
    manifest = read_manifest(out)
    if manifest.get("model") != digest:
        manifest = {"version": MANIFEST_VERSION, "model": digest, "tiles": {}}
    todo = [i for i, t in enumerate(tiles) if not is_done(manifest, digest, t, sources[i], out)]
    kept = {t.name for t in tiles} - {tiles[i].name for i in todo}  # the records of tiles gone or to be redone go
    manifest["tiles"] = {name: entry for name, entry in manifest["tiles"].items() if name in kept}
    write_manifest(out, manifest)
    points = halo_points = rerun = 0
    n_workers = 0
    if todo:
        client, cluster = _client(scheduler, workers)
        try:
            n_workers = len(client.scheduler_info()["workers"])
            threads = _threads_per_worker(client, cluster)
            reference = survey_reference(client, tiles, fields)
            # the largest tiles first (their halos with them): the last tasks are the shortest, and no worker waits long for another at the end
            futures = {client.submit(label_tile, model_path, tiles[i], sources[i], str(out), reference, tile_points=tile_points or TILE_POINTS,
                                     threads=threads, model_digest=digest, pure=False, priority=tiles[i].points + sum(s.points for s in sources[i]) // 8,
                                     key=f"stacklsh-tile-{i}-{tiles[i].name}-{time.time_ns()}"): i for i in todo}
            from dask.distributed import as_completed

            started = time.perf_counter()
            with tqdm(total=len(tiles), initial=len(tiles) - len(todo), desc="tiles", unit="tile", disable=not progress) as bar:
                for future in as_completed(futures):
                    i = futures[future]
                    done = future.result()
                    rerun += done["written_before"]
                    points += done["points"]
                    halo_points += done["halo_points"]
                    manifest["tiles"][tiles[i].name] = {**_record(tiles[i], sources[i]), "points": done["points"], "output_size": done["output_size"]}
                    write_manifest(out, manifest)
                    bar.set_postfix_str(f"{points / max(1e-9, time.perf_counter() - started):,.0f} points/s", refresh=False)
                    bar.update()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return SurveySummary(tiles=len(tiles), labelled=len(todo), skipped=len(tiles) - len(todo), points=points, halo_points=halo_points,
                         seconds=time.perf_counter() - t0, workers=n_workers, written_before=rerun)


# -- training on a survey ----------------------------------------------------------------------
def _labelled_tiles(model, tile: SurveyTile, sources: list[SurveyTile], tile_points: int) -> LasTiles:
    """The sub-tiles of a labelled survey tile, with their halo from the tiles beside."""
    return LasTiles(tile.path, halo=model.reach, tile_points=tile_points, attributes=model.attributes,
                    halo_from=[(s.path, s.first - tile.first) for s in sources])


def tile_labels(tile: SurveyTile, table) -> np.ndarray:
    """The class index (uint8, 255 where none) of every point of a tile, read chunk by chunk."""
    from trainer.files import label_codes

    with LasChunks(tile.path) as chunks:
        return np.concatenate([label_codes(table, las_codes(points)) for _, points in chunks] or [np.empty(0, np.uint8)])


def tile_part(model, table, cloud: int, tile: SurveyTile, sources: list[SurveyTile], reference, *, cap: int | None, sample_size: int,
              tile_points: int, limits=None, sample_below=None, threads: int | None = None) -> CloudPart:
    """The first pass of a fit on one labelled tile, on a worker: the features of its points,
    each with its halo, and what the fit keeps of them (:func:`stacklsh.fitting.cloud_part`,
    the tile's rows numbered as in its file): the rows it learns and its encoding sample, cut
    by the whole fit's key ``limits`` and ``sample_below``."""
    from trainer.files import label_codes

    _use_threads(threads)
    parts = []
    with _labelled_tiles(model, tile, sources, tile_points) as tiles:
        for t in range(len(tiles)):
            rows, xyz, codes, core = tiles.tile_rows(t)
            labels = label_codes(table, codes)
            labels[~core] = UNLABELLED  # the halo: features and context only, learned in its own tile
            F = model.compute_features(xyz, fields=tiles.fields(t), reference=reference)[0]
            parts.append(cloud_part(model, cloud, xyz, labels, F, cap=cap, sample_size=sample_size, rows=rows, sample_from=core, limits=limits,
                                    sample_below=sample_below))
    return merge_parts(model, cloud, parts, tile.points, cap=cap, sample_size=sample_size)


def tile_context_rows(model, tile: SurveyTile, sources: list[SurveyTile], reference, chosen: np.ndarray, *, tile_points: int,
                      threads: int | None = None, solved=None):
    """The second pass on one tile, on a worker: the context rows of its rows ``chosen``
    (ascending, numbered as in its file), in their order, from ``model``'s local learners, as
    :func:`~stacklsh.fitting.context_part` sends them: their moments, and the rows at the
    positions ``solved`` among them (None: every one)."""
    _use_threads(threads)
    got_rows, got = [], []
    with _labelled_tiles(model, tile, sources, tile_points) as tiles:
        for t in range(len(tiles)):
            rows, xyz, _, core = tiles.tile_rows(t)
            at = np.minimum(np.searchsorted(chosen, rows), len(chosen) - 1)
            pick = np.flatnonzero(core & (chosen[at] == rows))
            if not len(pick):
                continue
            F = model.compute_features(xyz, fields=tiles.fields(t), reference=reference)[0]
            got_rows.append(rows[pick])
            got.append(context_rows_of(model, xyz, F, pick, inplace=True))
    rows = np.concatenate(got_rows)
    order = np.argsort(rows, kind="stable")
    if not np.array_equal(rows[order], chosen):  # cannot happen: the sub-tiles are those of the first pass
        raise RuntimeError(f"{tile.name}: the second pass met {len(rows)} of the {len(chosen)} points the first kept")
    return context_part(np.concatenate(got)[order], solved)


class SurveyFit(CloudsFit):
    """A batch fit on the labelled tiles of a survey, each tile a cloud whose features (with
    the halo of the tiles beside) are computed on a Dask worker, twice: for its rows to learn
    (:func:`tile_part`) and for their context rows (:func:`tile_context_rows`). The learners
    are fitted here, on what the workers send: the rows the fit keeps (thinned by the same keys
    as a fit in one process, their limits found first from the tiles' labels) and the encoding
    sample, never a tile's features whole."""

    def __init__(self, model, tiles: list[SurveyTile], sources, table, client, reference, *, max_points, encoding_points, tile_points: int,
                 threads: int | None, on_step=None):
        super().__init__(model, tiles, max_points, encoding_points, on_step)
        self.tiles, self.sources, self.table, self.client, self.reference = tiles, sources, table, client, reference
        self.options = {"tile_points": tile_points, "threads": threads}

    def first_parts(self):
        # the keys under which the fit keeps rows, from the labels and sizes alone: the workers send those rows, not every labelled one
        labels = self.client.gather(self.client.map(tile_labels, self.tiles, table=self.table, pure=False))
        seed = self.model.random_state
        limits = thinning_limits([(k, np.flatnonzero(y != UNLABELLED), y[y != UNLABELLED]) for k, y in enumerate(labels)], self.kept.cap, seed)
        del labels
        below = sample_limit([(k, tile.points) for k, tile in enumerate(self.tiles)], self.sample.size, seed)
        model = self.client.scatter(self.model, broadcast=True)
        futures = [self.client.submit(tile_part, model, self.table, k, tile, self.sources[k], self.reference, cap=self.kept.cap, sample_size=self.sample.size,
                                      limits=limits, sample_below=below, pure=False, **self.options) for k, tile in enumerate(self.tiles)]
        for k, future in enumerate(futures):
            self.step("features", k)
            yield k, future.result()
            futures[k] = None  # let the worker forget it

    def context_parts(self, selection: dict):
        model = self.client.scatter(self.model, broadcast=True)  # with its encoding and local learners now
        futures = {k: self.client.submit(tile_context_rows, model, tile, self.sources[k], self.reference, self.kept.chosen(k), solved=selection[k], pure=False, **self.options)
                   for k, tile in enumerate(self.tiles) if self.kept.chosen(k) is not None}
        for k in sorted(futures):
            self.step("context", k)
            yield (k, *futures.pop(k).result())


def fit_survey(model, inputs, table, *, scheduler: str | None = None, workers: int | None = None, max_points: int | None, point_spacing: float | None,
               tile_points: int = TILE_POINTS, encoding_points: int = ENCODING_POINTS, on_step=None) -> int:
    """Fit ``model`` (its class table ``table``, its attributes chosen) on the labelled survey
    of ``inputs`` (see :func:`survey_tiles`) on Dask (as :func:`classify_survey`): each tile's
    features with its halo, so each point's are those of the merged cloud; the tiles."""
    tiles = survey_tiles(inputs)
    start_fit(model, max_points, encoding_points)
    model.choose_scale(point_spacing)  # the reach, and so the halos, follows the scale
    sources = [[tiles[j] for j in js] for js in halo_sources(tiles, model.reach)]
    client, cluster = _client(scheduler, workers)
    try:
        reference = survey_reference(client, tiles, fields_read(model.attributes))
        fit = SurveyFit(model, tiles, sources, table, client, reference, max_points=max_points, encoding_points=encoding_points, tile_points=tile_points,
                        threads=_threads_per_worker(client, cluster), on_step=on_step)
        fit.run()  # its scale chosen above (fix_scale's step), before the halos
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return len(tiles)
