"""Inputs that may be crafted (issue 21, reproducers 7, 8, 12, 13, 14): image bombs, missing chunks, tampered
checkpoints, run configs and exports. Each is one ``citygeo: error:`` line (or one CityGeoError), never a
traceback, and nothing damaged is used or hidden."""

from __future__ import annotations

import json
import shutil
import struct
import zlib

import numpy as np
import pytest
from helpers.cli import fails
from helpers.pipeline import copy, tiny_pipeline
from PIL import Image

from citygeo.errors import CityGeoError
from citygeo.images import read_image
from pipeline.cli import main as cli


@pytest.fixture(scope="module")
def p(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png(w: int, h: int, extra: bytes = b"", idat: bytes | None = None) -> bytes:
    """A PNG file by hand: any header, extra chunks before the image data (a decompression bomb's shape)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\0" * 16) if idat is None else idat
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + extra + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    (d / "bomb.png").write_bytes(png(20000, 20000))
    (d / "bomb65535.png").write_bytes(png(65535, 65535))
    rows = zlib.compress(b"".join(b"\0" + b"\0" * 40 for _ in range(30)))
    ztxt = _chunk(b"zTXt", b"Comment\x00\x00" + zlib.compress(b"a" * 50_000_000))
    (d / "ztxt.png").write_bytes(png(40, 30, ztxt, rows))
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(d / "gray.jpg", format="JPEG")
    shutil.copy(d / "gray.jpg", d / "gray.png")
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(d / "ok.png")
    (d / "truncated.png").write_bytes((d / "ok.png").read_bytes()[:40])
    return d


# -- 7 and 14: image bombs and a JPEG named .png -----------------------------------------------------------
@pytest.mark.parametrize(("name", "needle"), [("bomb.png", "20000x20000 pixels; refused"),
                                              ("bomb65535.png", "65535x65535 pixels; refused"),
                                              ("ztxt.png", "text chunk"),
                                              ("gray.png", "a JPEG file (named .png)"),
                                              ("truncated.png", "truncated PNG")])
def test_locate_refuses_image_bombs_and_a_renamed_jpeg(p, images, capsys, name, needle):
    fails(capsys, ["locate", p.run, "--edges", images / name, "--faces", images / "ok.png", "--refine", "none"],
          f"--edges {images / name}", needle)


def test_a_jpeg_is_read_as_what_it_is(p, images, capsys):
    """The real format decides and the name must agree: a JPEG mask named .jpg is read (masks may be JPEG), the
    same bytes named .png are refused; a JPEG label map is refused (lossy compression changes class ids)."""
    assert read_image(images / "gray.jpg", formats=("png", "jpeg")).format == "jpeg"
    with pytest.raises(CityGeoError, match=r"a JPEG file \(named .png\).*rename it gray.jpg"):
        read_image(images / "gray.png", formats=("png", "jpeg"))
    fails(capsys, ["locate", p.run, "--labels", images / "gray.jpg", "--label-set", "cityscapes", "--refine", "none"],
          f"--labels {images / 'gray.jpg'}", "a JPEG file; expected a PNG", "lossy")


def test_read_image_checks_before_decoding(images):
    pic = read_image(images / "ok.png", expect=(40, 30))
    assert pic.pixels.shape == (30, 40) and pic.format == "png"
    with pytest.raises(CityGeoError, match="expected 20x10"):
        read_image(images / "ok.png", expect=(20, 10))
    with pytest.raises(CityGeoError, match="refused"):
        read_image(images / "ok.png", max_pixels=100)
    assert read_image(images / "gray.jpg", formats=("jpeg",)).format == "jpeg"  # the real format decides
    with pytest.raises(CityGeoError, match="Decompressed data too large|text chunk"):
        read_image(images / "ztxt.png")


# -- 8: missing chunks ---------------------------------------------------------------------------------------
def test_locate_and_corrupt_refuse_a_store_with_a_missing_chunk(p, tmp_path, capsys):
    q = copy(p.queries, tmp_path / "Q")
    (q / "images.zarr" / "edges" / "c" / "0" / "0" / "0").unlink()
    fails(capsys, ["locate", p.run, q, "-o", tmp_path / "O", "--refine", "none"], "missing chunk", "edges/c/0/0/0")
    fails(capsys, ["corrupt", q, "-o", tmp_path / "C", "--edge-drop", "0.2"], "missing chunk", "edges/c/0/0/0")
    assert not (tmp_path / "O").exists() and not (tmp_path / "C").exists()  # nothing written, damage not hidden


def test_corrupt_never_writes_a_chunk_it_did_not_read_whole(p, tmp_path, capsys):
    q = copy(p.queries, tmp_path / "Q")
    (q / "images.zarr" / "faces" / "c" / "0" / "0" / "0").write_bytes(b"garbage")
    fails(capsys, ["corrupt", q, "-o", tmp_path / "C"], "faces/c/0/0/0")
    assert not (tmp_path / "C").exists()


# -- 12: tampered checkpoints and run configs -----------------------------------------------------------------
def _tampered_checkpoint(p, path, change):
    import torch

    ck = torch.load(p.run / "last.pt", map_location="cpu", weights_only=True)
    change(ck)
    torch.save(ck, path)
    return path


def test_checkpoints_with_wrong_shapes_or_no_channels(p, tmp_path, capsys):
    import torch

    def shapes(ck):
        k = next(k for k, v in ck["model"].items() if v.ndim == 4)
        ck["model"][k] = torch.zeros(3, 3, 3, 3)

    wrong = _tampered_checkpoint(p, tmp_path / "shapes.pt", shapes)
    nochan = _tampered_checkpoint(p, tmp_path / "nochan.pt", lambda ck: ck.pop("channels"))
    run = copy(p.run, tmp_path / "R")
    fails(capsys, ["eval", run, "--checkpoint", wrong], "shapes.pt", "wrong shape")
    fails(capsys, ["eval", run, "--checkpoint", nochan], "nochan.pt", "channels")
    fails(capsys, ["train", p.dataset, "-o", tmp_path / "R2", "--init", wrong, "--input", "edges+faces",
                   "--epochs", "1", "-q"], "shapes.pt",
          "wrong shape")
    assert not (tmp_path / "R2").exists()


def test_a_damaged_run_config_is_one_error(p, tmp_path, capsys):
    run = copy(p.run, tmp_path / "R")
    (run / "config.json").write_text(json.dumps({"image_hw": "abc", "aoi": 5}))
    for argv in (["locate", run, p.queries, "-o", tmp_path / "O", "--refine", "none"], ["eval", run]):
        fails(capsys, argv, f"{run / 'config.json'}: a damaged run config", "task", "image_hw", "aoi")


def test_locate_does_not_hint_a_flag_it_lacks(p, tmp_path, capsys):
    run = copy(p.run, tmp_path / "R")
    cfg = json.loads((run / "config.json").read_text())
    cfg["dataset"] = cfg["dataset_abs"] = str(tmp_path / "gone")
    (run / "config.json").write_text(json.dumps(cfg))
    err = fails(capsys, ["locate", run, p.queries, "-o", tmp_path / "O"], "is gone", "--refine none")
    assert "--dataset" not in err


def test_export_refuses_an_unknown_architecture(p, tmp_path, capsys):
    bad = _tampered_checkpoint(p, tmp_path / "arch.pt", lambda ck: ck.update(arch="resnet9000"))
    fails(capsys, ["export", bad, "-o", tmp_path / "E"], "arch.pt", "resnet9000")
    assert not (tmp_path / "E").exists()


# -- 13: tampered exports ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(p, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "E"
    assert cli(["export", p.run, "-o", str(out), "-q"]) == 0
    return out


def _weights(folder, data: bytes, fix_sha: bool = True) -> None:
    import hashlib

    (folder / "model.safetensors").write_bytes(data)
    if fix_sha:  # a crafted folder: the config's sha256 made to match, so the header checks are reached
        cfg = json.loads((folder / "config.json").read_text())
        cfg["sha256"] = hashlib.sha256(data).hexdigest()
        (folder / "config.json").write_text(json.dumps(cfg))


def _header(folder) -> tuple[dict, bytes]:
    raw = (folder / "model.safetensors").read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8:8 + n]), raw[8 + n:]


def _with_header(header: dict, body: bytes) -> bytes:
    h = json.dumps(header).encode()
    return struct.pack("<Q", len(h)) + h + body


def _first(header: dict) -> str:
    return next(k for k in header if k != "__metadata__")


def _set(key, value):
    def change(folder):
        cfg = json.loads((folder / "config.json").read_text())
        cfg[key] = value
        (folder / "config.json").write_text(json.dumps(cfg))
    return change


def _tensor(field, value):
    def change(folder):
        h, body = _header(folder)
        h[_first(h)][field] = value
        _weights(folder, _with_header(h, body))
    return change


def _flip(folder):
    raw = bytearray((folder / "model.safetensors").read_bytes())
    raw[-100] ^= 0xFF
    _weights(folder, bytes(raw), fix_sha=False)


TAMPER = {
    "header length 2^62": lambda f: _weights(f, struct.pack("<Q", 1 << 62) + b"{}"),
    "header not JSON": lambda f: _weights(f, struct.pack("<Q", 8) + b"{notjson" + b"\0" * 64),
    "header a list": lambda f: _weights(f, _with_header([], b"")),  # type: ignore[arg-type]
    "huge shape": _tensor("shape", [1 << 40, 1 << 40]),
    "huge offsets": _tensor("data_offsets", [0, 1 << 60]),
    "wrong dtype": _tensor("dtype", "Q99"),
    "truncated": lambda f: _weights(f, (f / "model.safetensors").read_bytes()[:5000]),
    "a pickle": lambda f: _weights(f, b"\x80\x04\x95" + b"cos\nsystem\n" * 10),
    "empty": lambda f: _weights(f, b""),
    "flipped bytes": _flip,
    "sha256 not hex": _set("sha256", "zz"),
    "arch resnet9000": _set("arch", "resnet9000"),
    "arch a number": _set("arch", 5),
    "channels a string": _set("channels", "edges"),
    "channels unknown": _set("channels", ["edges", "smell"]),
    "in_channels text": _set("in_channels", "two"),
    "in_channels wrong": _set("in_channels", 3),
    "outputs": _set("outputs", 9),
    "labels missing": _set("labels", None),
    "labels aoi bad": _set("labels", {"aoi": {"origin": "x"}, "orientation": "quaternion"}),
    "orientation bad": _set("labels", {"aoi": {"origin": [0, 0], "size": [1, 1]}, "orientation": "spiral"}),
    "weights outside": _set("weights", "../../other/model.safetensors"),
    "weights absolute": _set("weights", "/etc/passwd"),
    "weights a number": _set("weights", 7),
    "weights missing file": _set("weights", "nope.safetensors"),
    "format": _set("format", "other"),
    "version": _set("version", 99),
    "image_hw": _set("image_hw", "abc"),
    "config a list": lambda f: (f / "config.json").write_text("[1, 2]"),
    "config not JSON": lambda f: (f / "config.json").write_text("{"),
    "config gone": lambda f: (f / "config.json").unlink(),
    "other tensor names": lambda f: _weights(f, _with_header(
        {"x": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}, b"\0\0\0\0")),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_load_exported_refuses_a_tampered_export(exported, tmp_path, case):
    from learn import load_exported

    folder = copy(exported, tmp_path / "E")
    TAMPER[case](folder)
    with pytest.raises(CityGeoError) as exc:
        load_exported(folder)
    assert str(folder) in str(exc.value), exc.value


def test_an_untampered_export_loads(exported):
    from learn import load_exported

    model, cfg = load_exported(exported)
    assert cfg["arch"] == "resnet18-w0.25" and not model.training
