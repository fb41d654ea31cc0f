"""``citygeo serve``: the service through Starlette's test client (in-process worker), as an app would use it."""

from __future__ import annotations

import json
import logging
import threading

import numpy as np
import pytest
from helpers.pipeline import tree_digest
from helpers.serving import serving_files

from pipeline.cli import main as cli

pytest.importorskip("starlette")
pytestmark = pytest.mark.filterwarnings("ignore:Using .httpx. with .starlette.testclient.")
SEARCH = "fast"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return serving_files(tmp_path_factory)


@pytest.fixture(scope="module")
def service(files):
    from starlette.testclient import TestClient

    from pipeline.serve.app import create_app
    from pipeline.serve.workers import Pool

    before = tree_digest(files.run)
    pool = Pool(files.run, workers=0, queue=2, search=SEARCH)
    app = create_app(pool)
    with TestClient(app) as client:
        client.pool = pool
        client.app_ = app
        yield client
    assert tree_digest(files.run) == before  # the map is never written to


def post(client, files=None, **fields):
    up = {k: (k + ".png", v if isinstance(v, bytes) else v.read_bytes(), "image/png") for k, v in (files or {}).items()}
    return client.post("/locate", files=up, data={k: str(v) for k, v in fields.items()})


def cli_answer(capsys, files, *argv):
    capsys.readouterr()
    assert cli(["locate", str(files.run), *map(str, argv), "--search", SEARCH, "-q"]) == 0
    return json.loads(capsys.readouterr().out)


def test_health_and_map(service, files):
    h = service.get("/health").json()
    assert h["status"] == "ok" and h["kind"] == "aoi" and h["capacity"] == 3
    m = service.get("/map").json()
    assert m["kind"] == "aoi" and m["crs"] == "EPSG:25833" and m["camera"] == {"width": 40, "height": 30,
                                                                              "fov_deg": 60.0}
    w, s, e, n = m["extent_wsen"]
    assert 13.39 < w < e < 13.41 and 52.49 < s < n < 52.51
    feats = m["footprints"]["features"]
    assert feats and all(f["geometry"]["type"] in ("Polygon", "MultiPolygon") for f in feats)
    lon, lat = np.array(feats[0]["geometry"]["coordinates"][0] if feats[0]["geometry"]["type"] == "Polygon"
                        else feats[0]["geometry"]["coordinates"][0][0]).mean(axis=0)
    assert 13.3 < lon < 13.5 and 52.4 < lat < 52.6  # WGS84, longitude first (GeoJSON)
    page = service.get("/")
    assert page.status_code == 200 and "app.js" in page.text and service.get("/static/app.js").status_code == 200


def test_answers_equal_the_cli(service, files, capsys):
    """A label map and a pair of masks, with and without a prior: the CLI's single-query JSON, to 0.5 m."""
    cases = [({"labels": files.labels[0]}, {"label_set": "cityscapes"}, ["--labels", files.labels[0],
                                                                          "--label-set", "cityscapes"]),
             ({"edges": files.edges, "faces": files.faces}, {}, ["--edges", files.edges, "--faces", files.faces])]
    v = files.views[1]
    cases.append(({"labels": files.labels[1]}, {"label_set": "cityscapes", "x": v.x + 3, "y": v.y, "radius_m": 10},
                  ["--labels", files.labels[1], "--label-set", "cityscapes", "--prior-xy", f"{v.x + 3},{v.y}",
                   "--radius", "10"]))
    for up, fields, argv in cases:
        r = post(service, up, **fields)
        assert r.status_code == 200, r.text
        got, want = r.json(), cli_answer(capsys, files, *argv)
        assert set(got) - {"warnings"} == set(want)
        assert np.hypot(got["x"] - want["x"], got["y"] - want["y"]) <= 0.5, (got, want)
        assert abs((got["heading_deg"] - want["heading_deg"] + 180) % 360 - 180) < 1.0
        assert got["localized"] == want["localized"] and got["crs"] == "EPSG:25833"
    assert got["prior"]["radius_m"] == 10 and got["prior"]["source"] == "given"


def test_concurrent_answers_equal_sequential_ones(service, files):
    reqs = [({"labels": p}, {"label_set": "cityscapes"}) for p in files.labels[:2]]
    reqs.append(({"edges": files.edges, "faces": files.faces}, {}))
    seq = [post(service, up, **f).json() for up, f in reqs]
    out: dict[int, dict] = {}

    def one(i: int) -> None:
        out[i] = post(service, reqs[i][0], **reqs[i][1]).json()

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(reqs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, want in enumerate(seq):
        assert out[i]["x"] == want["x"] and out[i]["y"] == want["y"] and out[i]["yaw_deg"] == want["yaw_deg"]


def test_full_queue_is_503_with_retry_after(service, files):
    pool = service.pool
    pool.pending = pool.capacity  # every worker busy, the queue full
    try:
        r = post(service, {"labels": files.labels[0]}, label_set="cityscapes")
    finally:
        pool.pending = 0
    assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1 and "busy" in r.json()["error"]
    assert post(service, {"labels": files.labels[0]}, label_set="cityscapes").status_code == 200


def one_line_error(r, status, *words):
    assert r.status_code == status, r.text
    assert "\n" not in r.text and set(r.json()) == {"error"} and "Traceback" not in r.text
    for w in words:
        assert w in r.json()["error"], r.json()


def test_bad_input_is_a_4xx_with_one_line(service, files):
    import struct
    import zlib

    lab = {"labels": files.labels[0]}
    one_line_error(post(service, {"labels": b"GIF89a not a png at all"}, label_set="cityscapes"), 400, "labels")
    one_line_error(post(service, lab, label_set="pascal-voc"), 400, "label_set", "cityscapes")
    one_line_error(post(service, lab, label_set="/etc/passwd.toml"), 400, "label_set")  # no server paths
    one_line_error(post(service, lab, label_set="cityscapes", fov="nan"), 400, "fov", "finite")
    one_line_error(post(service, lab, label_set="cityscapes", lat="52.0", lon="inf"), 400, "lon")
    one_line_error(post(service, lab, label_set="cityscapes", lat="48.85", lon="2.35"), 400, "outside")
    one_line_error(post(service, lab, label_set="cityscapes", colour="blue"), 400, "unknown field")
    one_line_error(post(service, lab, label_set="cityscapes", lat="52.5"), 400, "lon")
    one_line_error(post(service, {}, label_set="cityscapes"), 400, "nothing to locate")
    # a PNG whose header claims 20000 x 20000 pixels: the image reader's limit
    ihdr = struct.pack(">IIBBBBB", 20000, 20000, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    big = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))
    one_line_error(post(service, {"labels": big}, label_set="cityscapes"), 400, "labels")
    one_line_error(service.get("/nowhere"), 404)
    one_line_error(service.get("/locate"), 405)
    one_line_error(service.post("/locate", content=b"{}", headers={"content-type": "application/json"}), 415)
    service.app_.state.max_body = 100  # the body limit (413 past it; the label map is a few hundred bytes)
    try:
        one_line_error(post(service, lab, label_set="cityscapes"), 413)
    finally:
        del service.app_.state.max_body


def test_a_disc_that_grazes_the_map_is_answered(service, files):
    from citygeo.bundle import read_bundle

    (x0, y0), _ = read_bundle(files.aoi).origin, None
    r = post(service, {"labels": files.labels[0]}, label_set="cityscapes", x=x0 - 8, y=y0 - 8, radius_m=15)
    assert r.status_code == 200, r.text
    assert r.json()["prior"]["radius_m"] == 15


def test_one_log_line_per_request_and_a_render(service, files, caplog):
    with caplog.at_level(logging.INFO, logger="citygeo"):
        r = post(service, {"labels": files.labels[0]}, label_set="cityscapes", render="true")
    lines = [rec.getMessage() for rec in caplog.records]
    assert len(lines) == 1 and lines[0].startswith("serve: POST /locate 200 "), lines  # nothing else logged
    assert any("field of view" in w for w in r.json()["warnings"])  # the CLI's warning, in the answer
    import base64
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(base64.b64decode(r.json()["render_png"])))
    assert img.size == (40, 30)  # the query camera: the run's size (the 80x60 label map fitted to it)


def test_serve_command_refuses_in_one_line(files, capsys, tmp_path):
    import socket

    from helpers.cli import fails

    fails(capsys, ["serve", tmp_path / "nowhere"], "no such map")
    with socket.socket() as s:  # a port in use
        s.bind(("127.0.0.1", 0))
        s.listen()
        fails(capsys, ["serve", files.run, "--port", str(s.getsockname()[1])], "cannot listen")
