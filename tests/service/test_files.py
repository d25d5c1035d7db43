"""``POST /v1/classify`` with LAS/LAZ, PLY and PCD bodies: answered with the same kind of file, labelled."""

from __future__ import annotations

import io
import json

import laspy
import numpy as np
import pytest
from fastapi.testclient import TestClient
from laspy.vlrs.known import WktCoordinateSystemVlr

from service.gateway import create_app
from service.settings import GatewaySettings
from stacklsh.classes import ASPRS_CODE_OF_CLASS
from stacklsh.io import read_pcd_bytes, read_ply_bytes, write_ply
from stacklsh.synthetic import street_scene

LAS, LAZ, PLY, PCD = "application/vnd.las", "application/vnd.laszip", "application/x-ply", "application/x-pcd"
TOKEN = "s3cret-token"
CODES = np.asarray(ASPRS_CODE_OF_CLASS)
WKT = 'PROJCS["ETRS89 / UTM zone 32N",GEOGCS["ETRS89",DATUM["European_Terrestrial_Reference_System_1989"]]]'


class _StubModel:
    """Class ``i % 5`` for point ``i``: every class, pole included, and the order shows."""

    def classes_table(self):
        return None  # Oakland's

    def decision_function(self, points, timings=None):
        scores = np.zeros((len(points), 5))
        scores[np.arange(len(points)), np.arange(len(points)) % 5] = 1.0
        return scores

    def proba_from_scores(self, scores):
        return scores


@pytest.fixture
def client(bus, monkeypatch):
    with TestClient(create_app(GatewaySettings(connect=bus, prefix="gwf", max_body_bytes=200_000, max_points=2000))) as c:
        monkeypatch.setattr(c.app.state.gateway.assembler, "model", lambda: (_StubModel(), 7))
        yield c


def _las(point_format: int, n: int = 600, *, compress: bool = False, withheld=None) -> bytes:
    """A georeferenced LAS/LAZ tile (a WKT CRS), with an extra VLR, its own scales and offsets, and some fields."""
    points, _ = street_scene(n, seed=11)
    header = laspy.LasHeader(point_format=point_format, version="1.4" if point_format >= 6 else "1.2")
    header.scales = np.array([0.001, 0.002, 0.0005])
    header.offsets = np.array([512_000.0, 5_400_000.0, 100.0])
    header.system_identifier = "stacklsh test"
    header.vlrs.append(WktCoordinateSystemVlr(WKT))
    header.vlrs.append(laspy.VLR(user_id="stacklsh", record_id=42, description="kept", record_data=b"hello vlr"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0] + 512_010.0, points[:, 1] + 5_400_020.0, points[:, 2] + 101.0
    las.intensity = np.arange(n, dtype=np.uint16)
    las.classification = np.ones(n, dtype=np.uint8)
    if withheld is not None:
        las.withheld = np.asarray(withheld, np.uint8)
    out = io.BytesIO()
    las.write(out, do_compress=compress)
    return out.getvalue()


def _json_labels(client, points) -> np.ndarray:
    r = client.post("/v1/classify", content=json.dumps({"frame": "j", "seq": 1, "points": np.asarray(points).tolist()}),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 200, r.text
    return np.asarray(r.json()["labels"])


def _same_but_classification(sent: laspy.LasData, got: laspy.LasData) -> None:
    assert len(got.points) == len(sent.points)
    for axis in "XYZ":  # the integer records: the coordinates to the last digit
        assert np.array_equal(got[axis], sent[axis])
    assert np.array_equal(got.header.scales, sent.header.scales) and np.array_equal(got.header.offsets, sent.header.offsets)
    assert got.header.system_identifier == sent.header.system_identifier
    assert np.array_equal(got.intensity, sent.intensity)
    vlr = next(v for v in got.header.vlrs if v.user_id == "stacklsh")
    assert vlr.record_id == 42 and vlr.record_data == b"hello vlr"
    crs = next(v for v in got.header.vlrs if isinstance(v, WktCoordinateSystemVlr))
    assert crs.string.rstrip("\0") == WKT


@pytest.mark.parametrize(("media", "compress"), [(LAS, False), (LAZ, True)])
def test_a_las_or_laz_body_comes_back_as_the_same_file_classified(client, media, compress):
    body = _las(6, compress=compress)
    r = client.post("/v1/classify", content=body, headers={"Content-Type": media})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == media and r.headers["x-stacklsh-model-version"] == "7"
    assert "x-stacklsh-note" not in r.headers
    sent, got = laspy.read(io.BytesIO(body)), laspy.read(io.BytesIO(r.content))
    assert got.header.point_format.id == 6 and got.header.are_points_compressed == compress
    _same_but_classification(sent, got)
    labels = _json_labels(client, np.column_stack([sent.x, sent.y, sent.z]))
    assert np.array_equal(got.classification, CODES[labels]) and 64 in got.classification


def test_a_point_format_3_file_with_poles_moves_to_7_and_says_so(client):
    body = _las(3)
    r = client.post("/v1/classify", content=body, headers={"Content-Type": LAS})
    assert r.status_code == 200, r.text
    assert "point format 7" in r.headers["x-stacklsh-note"] and "pole" in r.headers["x-stacklsh-note"]
    sent, got = laspy.read(io.BytesIO(body)), laspy.read(io.BytesIO(r.content))
    assert got.header.point_format.id == 7 and str(got.header.version) == "1.4"
    _same_but_classification(sent, got)
    assert np.array_equal(got.gps_time, sent.gps_time) and np.array_equal(got.red, sent.red)
    labels = _json_labels(client, np.column_stack([sent.x, sent.y, sent.z]))
    assert np.array_equal(got.classification, CODES[labels])


@pytest.mark.parametrize("point_format", [3, 6])
def test_a_withheld_point_keeps_its_classification(client, point_format):
    withheld = np.arange(600) % 7 == 3  # flagged not to be processed
    body = _las(point_format, withheld=withheld)
    r = client.post("/v1/classify", content=body, headers={"Content-Type": LAS})
    assert r.status_code == 200, r.text
    sent, got = laspy.read(io.BytesIO(body)), laspy.read(io.BytesIO(r.content))
    _same_but_classification(sent, got)
    labels = _json_labels(client, np.column_stack([sent.x, sent.y, sent.z]))
    assert np.array_equal(np.asarray(got.withheld).astype(bool), withheld)
    assert (np.asarray(got.classification)[withheld] == 1).all()  # as sent
    assert np.array_equal(np.asarray(got.classification)[~withheld], CODES[labels][~withheld])


def test_a_ply_body_comes_back_as_the_projects_ply_with_labels(client, tmp_path):
    points, _ = street_scene(400, seed=12)
    write_ply(tmp_path / "in.ply", points.astype(np.float64) + 1000.0, np.zeros(len(points), np.uint8))
    body = (tmp_path / "in.ply").read_bytes()
    r = client.post("/v1/classify", content=body, headers={"Content-Type": PLY})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == PLY
    sent, got = read_ply_bytes(body), read_ply_bytes(r.content)
    assert np.array_equal(got.points, sent.points)
    assert np.array_equal(got.labels, _json_labels(client, sent.points))


def _pcd(points: np.ndarray) -> bytes:
    """An ascii PCD as a sensor's driver writes one: x y z, intensity and a packed rgb."""
    n = len(points)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity rgb\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA ascii\n")
    rows = "".join(f"{x:.3f} {y:.3f} {z:.3f} {i % 100} {0x336699}\n" for i, (x, y, z) in enumerate(points))
    return (head + rows).encode()


def test_a_pcd_body_comes_back_as_a_binary_pcd_with_a_label_field(client):
    points, _ = street_scene(400, seed=13)
    body = _pcd(points + 1000.0)
    r = client.post("/v1/classify", content=body, headers={"Content-Type": PCD})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == PCD and r.content.split(b"DATA ")[1].startswith(b"binary\n")
    sent, got = read_pcd_bytes(body), read_pcd_bytes(r.content)
    assert np.array_equal(got.points, sent.points)  # double x, y, z: the file's coordinates, every digit
    assert got.fields["label"].dtype == np.uint32
    assert np.array_equal(got.fields["label"], _json_labels(client, sent.points))


@pytest.mark.parametrize("media", [PLY, PCD])
def test_rows_without_a_return_come_back_in_their_place_with_label_255(client, tmp_path, media):
    import pypcd4

    from stacklsh.io import pcd_bytes, ply_bytes

    points, _ = street_scene(400, seed=14)
    organised = np.full((500, 3), np.nan)
    organised[100:] = points + 1000.0  # an organised scan's first 100 pixels without a return
    write = pcd_bytes if media == PCD else ply_bytes
    r = client.post("/v1/classify", content=write(organised, np.zeros(500, np.uint8)), headers={"Content-Type": media})
    assert r.status_code == 200, r.text
    got = (read_pcd_bytes if media == PCD else read_ply_bytes)(r.content)
    assert got.file_rows == 500 and got.rows.tolist() == list(range(100, 500))
    assert np.array_equal(got.points, points + 1000.0)
    if media == PCD:
        (tmp_path / "answer.pcd").write_bytes(r.content)
        every_row = pypcd4.PointCloud.from_path(tmp_path / "answer.pcd").pc_data  # each of the 500 rows, as PCL reads them
        x, labels = every_row["x"], every_row["label"]
    else:  # double x, y, z and a uchar label after the header, as write_ply writes them
        every_row = np.frombuffer(r.content.split(b"end_header\n", 1)[1], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("label", "u1")])
        x, labels = every_row["x"], every_row["label"]
    assert len(labels) == 500 and np.isnan(x[:100]).all()
    assert (labels[:100] == 255).all() and np.array_equal(labels[100:], _json_labels(client, points + 1000.0))


@pytest.mark.parametrize("media", [LAS, LAZ, PLY, PCD])
def test_a_corrupt_or_truncated_file_gets_400_with_its_reason_and_is_counted(client, media, tmp_path):
    if media == PLY:
        write_ply(tmp_path / "in.ply", np.ones((100, 3)), np.zeros(100, np.uint8))
        body = (tmp_path / "in.ply").read_bytes()
    elif media == PCD:
        body = _pcd(street_scene(100, seed=14)[0])
    else:
        body = _las(6, compress=media == LAZ)
    for cut in (body[: len(body) - 100], b"not a point cloud at all"):
        r = client.post("/v1/classify", content=cut, headers={"Content-Type": media})
        assert r.status_code == 400, r.text
        assert r.json()["detail"]["reason"] == "bad_file" and r.json()["detail"]["message"]
    assert 'stacklsh_messages_rejected_total{key="http_classify",reason="bad_file",role="gateway"} 2.0' in client.get("/metrics").text
    assert client.get("/healthz").status_code == 200


def test_a_truncated_las_names_the_truncation(client):
    body = _las(6)
    r = client.post("/v1/classify", content=body[: len(body) - 30 * 10], headers={"Content-Type": LAS})
    assert r.status_code == 400 and "truncated" in r.json()["detail"]["message"], r.text


def test_files_over_the_limits_get_413(client):
    big = _las(6, n=2500)  # over max_points, under max_body_bytes
    assert len(big) < 200_000
    r = client.post("/v1/classify", content=big, headers={"Content-Type": LAS})
    assert r.status_code == 413 and "2,500 points" in r.json()["detail"]["message"], r.text
    r = client.post("/v1/classify", content=b"\0" * 250_000, headers={"Content-Type": LAZ})
    assert r.status_code == 413 and "limit" in r.json()["detail"]["message"]
    # a PCD whose header counts more points than max_points: refused before its points are read
    r = client.post("/v1/classify", content=_pcd(np.zeros((10, 3))).replace(b"POINTS 10", b"POINTS 5000").replace(b"WIDTH 10", b"WIDTH 5000"),
                    headers={"Content-Type": PCD})
    assert r.status_code == 413 and "5,000 points" in r.json()["detail"]["message"], r.text


def test_a_file_needs_the_token_when_classify_is_guarded_and_a_model_otherwise(bus):
    body = _las(6, n=100)
    with TestClient(create_app(GatewaySettings(connect=bus, prefix="gwf", api_token=TOKEN, guard_classify=True))) as client:
        r = client.post("/v1/classify", content=body, headers={"Content-Type": LAS})
        assert r.status_code == 401 and r.json()["detail"]["reason"] == "unauthorised"
        r = client.post("/v1/classify", content=body, headers={"Content-Type": LAS, "Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 503 and r.json()["detail"]["reason"] == "no_model"


def test_train_still_refuses_files(client):
    r = client.post("/v1/train", content=_las(6, n=100), headers={"Content-Type": LAS})
    assert r.status_code == 415 and r.json()["detail"]["reason"] == "content_type"
