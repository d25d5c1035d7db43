"""The viewer (``GET /``) in a real headless browser (Debian's Chromium, driven by playwright)
against a real fleet on loopback (``stacklsh up`` with a real Zenoh router): the page draws
each labelled scan in its class colours, in proportion to the labels the fleet sent, with the
labels message's counts in its legend; it follows new scans live; a file dropped on it comes
back classified; with the token on it asks for the token once.

The scans are synthetic streets kept to one point per 0.25 m x-y cell, at the cell's centre,
and the model learned such streets: seen from the top, no point hides another, so each
point is one square of the point size in pixels and a class's share of the pixels is its
share of the labels."""

from __future__ import annotations

import base64

import numpy as np
import pytest
from gateway_helpers import served

from bench.viewer_shot import chromium_path, launch_chromium, wait_for_frame
from service.settings import GatewaySettings
from stacklsh.display import rgb_bytes
from stacklsh.io import read_ply_bytes, write_ply
from worker.localfleet import running_fleet

pytestmark = pytest.mark.skipif(chromium_path() is None, reason="Debian's chromium is not installed (apt-get install chromium): the viewer's browser test needs it")

PREFIX = "viewer"
TOKEN = "viewer-token"
#: x-y cell of the scans (m): at the page's scale (about 20 px a metre) 5 px apart, more than POINT_PX
CELL = 0.25
POINT_PX = 3
#: a class's pixels are POINT_PX**2 times its labels, within this share of them and one point
PIXEL_TOLERANCE = 0.01
VIEWPORT = {"width": 1200, "height": 700}


def one_point_a_cell(seed: int, n: int = 60_000):
    """A synthetic street kept to one point per CELL x CELL column, moved to the column's centre; its labels."""
    from stacklsh.synthetic import street_scene

    points, labels = street_scene(n, seed=seed)
    cells = np.floor(points[:, :2] / CELL).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    first = np.sort(first)
    points = points[first]
    points[:, :2] = (cells[first] + 0.5) * CELL
    return points, labels[first]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    from stacklsh.model import StackedLSHClassifier
    from stacklsh.snapshot import save_model

    tmp = tmp_path_factory.mktemp("viewer")
    save_model(StackedLSHClassifier(bits=2, folds=2, features="compact").fit(*one_point_a_cell(1)), tmp / "model.slh")
    with running_fleet(tmp, PREFIX, features=None, bits=None, model=str(tmp / "model.slh")) as f:
        f.client.wait_for(lambda: f.client.get("/readyz")[0] == 200, 30, "the fleet's gateway to assemble the model")
        yield f


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    p = context.new_page()
    errors = []
    p.on("pageerror", errors.append)
    yield p
    context.close()
    assert errors == [], errors


def _scan(fleet, sensor: str, seq: int, points) -> np.ndarray:
    fleet.client.scan(f"{sensor}-frame", seq, points, sensor=sensor)
    got = fleet.client.labels(f"{sensor}-frame", seq, timeout=30)
    assert got is not None, fleet.log()
    doc, _ = got
    assert doc["status"] == "labelled" and len(doc["labels"]) == len(points)
    return doc["labels"]


def _legend(page) -> dict[str, int]:
    rows = page.eval_on_selector_all("#legend tbody tr", "rows => rows.map(r => [r.dataset.class, Number(r.querySelector('.count').dataset.value)])")
    return dict(rows)


def _expected_legend(labels, names=("vegetation", "wire", "pole", "ground", "facade")) -> dict[str, int]:
    return dict(zip(names, np.bincount(labels, minlength=len(names)).tolist()))


def _class_pixels(page, colours) -> np.ndarray:
    """Pixels of each class colour in a screenshot of the drawing."""
    import io

    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(page.locator("#view").screenshot())).convert("RGB")).reshape(-1, 3).astype(np.int16)
    return np.array([int((np.abs(image - rgb).max(axis=1) <= 2).sum()) for rgb in rgb_bytes(colours).astype(np.int16)])


def test_scans_are_drawn_in_their_class_colours_in_proportion_to_their_labels_and_followed_live(fleet, page):
    # the scan first, then the page, which opens on the latest sensor (the file's other tests
    # may have shown others): a request of the viewer's first, so that the gateway keeps it
    assert fleet.client.get("/v1/view")[0] == 200
    points, _ = one_point_a_cell(7)
    labels = _scan(fleet, "van", 1, points)
    present = np.bincount(labels, minlength=5)
    assert (present > 0).sum() >= 3, present  # several classes to tell apart
    page.goto(f"http://{fleet.client.http}/")
    page.wait_for_function("document.getElementById('status').textContent.startsWith('live')")
    wait_for_frame(page, "van", 1)
    assert _legend(page) == _expected_legend(labels)

    page.click("#view-top")
    page.eval_on_selector("#size", "(el, v) => { el.value = v; el.dispatchEvent(new Event('input')); }", POINT_PX)
    colours = [c["colour"] for c in fleet.client.get("/v1/view")[1]["classes"]]
    pixels = _class_pixels(page, colours)
    # no point hides another: each is a square of POINT_PX, so each class's pixels count its points
    expected = POINT_PX ** 2 * present
    assert (np.abs(pixels - expected) <= PIXEL_TOLERANCE * expected + POINT_PX ** 2).all(), (pixels, expected)

    # live: a burst of scans; the page ends on the last, drawn with its own labels (the others may be skipped)
    for seq in range(2, 7):
        labels = _scan(fleet, "van", seq, one_point_a_cell(seq + 10)[0])
    wait_for_frame(page, "van", 6)
    assert _legend(page) == _expected_legend(labels)
    # a second sensor appears in the picker; choosing it draws its scan
    other = _scan(fleet, "mast", 1, points[::2])
    page.wait_for_function("[...document.getElementById('sensor').options].some(o => o.value === 'mast')")
    page.select_option("#sensor", "mast")
    wait_for_frame(page, "mast", 1)
    assert _legend(page) == _expected_legend(other)
    assert page.text_content("#m-latency").startswith("p50 ")
    page.wait_for_function("document.getElementById('m-version').textContent !== '-'")
    assert page.eval_on_selector_all("#class-table tbody tr", "rows => rows.length") == 5


def _drop(page, name: str, data: bytes) -> None:
    """Drop a file on the page's drop zone (a DragEvent carrying it, as a browser makes one)."""
    page.evaluate("""([name, b64]) => {
        const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
        const transfer = new DataTransfer();
        transfer.items.add(new File([bytes], name));
        document.getElementById("drop").dispatchEvent(new DragEvent("drop", { dataTransfer: transfer, bubbles: true, cancelable: true }));
    }""", [name, base64.b64encode(data).decode()])


def _dropped_and_downloaded(page, fleet, tmp_path) -> tuple[np.ndarray, np.ndarray]:
    """Drop a PLY street on the page; the labels of the file it offers for download, and the fleet's for the same file."""
    points, _ = one_point_a_cell(9)
    write_ply(tmp_path / "street.ply", points, np.zeros(len(points), np.uint8))
    data = (tmp_path / "street.ply").read_bytes()
    _drop(page, "street.ply", data)
    page.wait_for_selector("#download:not([hidden])", timeout=30_000)
    wait_for_frame(page, "file-street.ply", 0)
    with page.expect_download() as download:
        page.click("#download")
    assert download.value.suggested_filename == "street.classified.ply"
    got = read_ply_bytes(open(download.value.path(), "rb").read())
    assert np.allclose(got.points, points)
    status, body = fleet.client.post("/v1/classify", data, "application/x-ply", accept="application/x-ply")
    assert status == 200
    return got.labels, read_ply_bytes(body).labels


def test_a_file_dropped_on_the_page_is_classified_shown_and_offered_back(fleet, page, tmp_path):
    page.goto(f"http://{fleet.client.http}/")
    page.wait_for_function("document.getElementById('status').textContent.startsWith('live')")
    downloaded, direct = _dropped_and_downloaded(page, fleet, tmp_path)
    assert np.array_equal(downloaded, direct) and len(np.unique(downloaded)) >= 3  # labelled by the live model
    assert _legend(page) == _expected_legend(downloaded)
    assert "labelled by model v" in page.text_content("#file-status")


def test_with_the_token_on_the_page_asks_for_it_once(fleet, page, tmp_path):
    settings = GatewaySettings(connect=fleet.client.connect, prefix=PREFIX, api_token=TOKEN)
    with served(settings) as (base, app):
        fleet.client.wait_for(lambda: app.state.gateway.assembler.model()[0] is not None, 30, "the second gateway's model")
        page.add_init_script("""(() => { const open = HTMLDialogElement.prototype.showModal;
            HTMLDialogElement.prototype.showModal = function () { document.documentElement.dataset.asked = String(Number(document.documentElement.dataset.asked || 0) + 1); return open.call(this); }; })();""")
        page.goto(f"{base}/")
        page.wait_for_selector("#token-dialog[open]")
        page.fill("#token-input", "not-the-token")
        page.click("#token-submit")
        page.wait_for_function("document.getElementById('token-message').textContent.includes('refused')")
        page.fill("#token-input", TOKEN)
        page.click("#token-submit")
        page.wait_for_function("document.getElementById('status').textContent.startsWith('live')")
        assert page.evaluate("sessionStorage.getItem('stacklsh-token')") == TOKEN
        labels = _scan(fleet, "van", 100, one_point_a_cell(3)[0])
        wait_for_frame(page, "van", 100)
        assert _legend(page) == _expected_legend(labels)
        downloaded, direct = _dropped_and_downloaded(page, fleet, tmp_path)  # ?show= needs the token: the page has it
        assert np.array_equal(downloaded, direct)
        # one scan more, and the page has the state that counts it (its stream, with the token)
        latency = page.text_content("#m-latency")
        _scan(fleet, "van", 101, one_point_a_cell(4)[0])
        page.wait_for_function("(before) => document.getElementById('m-latency').textContent !== before", arg=latency)
        assert page.evaluate("document.documentElement.dataset.asked") == "2"  # the wrong token, then the right one: never again
        assert not page.is_visible("#token-dialog")
