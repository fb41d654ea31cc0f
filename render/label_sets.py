"""Label sets: the classes of a semantic segmentation mapped to what a lean image knows.

A label map (a segmenter's output: one class id per pixel) becomes four **roles** (:data:`ROLES`):
``building`` (the model's facets: faces), ``sky``, ``ground`` (flat, walkable or drivable surfaces: the
model's ground plane) and ``unknown`` (anything that hides or is not in a city model: vegetation, vehicles,
people, poles, walls and fences, bridges, unlabeled pixels). Unknown pixels are left out of the score, so
a class goes to ``building``, ``sky`` or ``ground`` only where it is that in every scene; where in doubt
it is unknown (ADE20K's ``wall`` and ``windowpane`` are mostly indoor walls and windows; a facade labelled
so leaves a hole, not a false "no building").

Built-in tables (:data:`BUILTIN`), checked against the datasets' published class lists:

* ``cityscapes``: the label ids of ``cityscapesscripts/helpers/labels.py`` (mcordts/cityscapesScripts), 0-33,
  plus the lane-line ids 34-45 of its newest version (ground); the ``*_labelIds.png`` ground truth. Kept
  here rather than imported: the PyPI package (2.3.0) lacks the lane lines and brings ``typing``, ``requests``,
  ``coloredlogs``, ``appdirs`` and ``pyquaternion`` along; a test compares ids 0-33 with its ``labels``.
* ``cityscapes-train``: the train ids of the same file (0-18, 19 lane lines; 255 = ignore), what most
  Cityscapes-trained segmenters output.
* ``ade20k``: the 150 classes of ``objectInfo150`` (CSAILVision/sceneparsing ``objectInfo150.txt``),
  ids 1-150 as in the SceneParsing annotations, 0 = other. A model that outputs 0-149 needs its ids
  shifted by one (a ``MAP.toml``).
* ``mapillary``: Mapillary Vistas v1.2, the 66 labels of its ``config.json`` in order (ids 0-65, 65 =
  unlabeled), as reproduced in Mask2Former's ``register_mapillary_vistas.py``.

A user's table is a TOML file (:func:`read_label_set`)::

    name = "my-segmenter"        # optional
    building = [2]               # class ids of each role
    sky = [10]
    ground = [0, 1, 9]
    unknown = [255]              # optional: every id not listed is unknown anyway

Label maps are single-channel or palette images of class ids; a colour (RGB) label map is read through the
set's colour table where it has one (Cityscapes and Mapillary publish theirs).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from citygeo.errors import CityGeoError

ROLES = ("unknown", "building", "sky", "ground")
"""Role codes: the index in this tuple (0 unknown, 1 building, 2 sky, 3 ground)."""
UNKNOWN, BUILDING, SKY, GROUND = range(4)
MAX_CLASS_ID = 65535
FOREIGN_SHARE = 0.5
"""A label map with more than this share of pixels holding ids the set does not define is refused (it is
most likely in another label set)."""


@dataclass(frozen=True)
class LabelSet:
    """Class ids to roles; ``names`` and ``colors`` where published; ``write_ids``: the class a role is
    written as by :func:`encode_roles` (``citygeo corrupt --label-set``)."""

    name: str
    roles: dict[int, int]
    names: dict[int, str] = field(default_factory=dict)
    colors: dict[tuple[int, int, int], int] = field(default_factory=dict)
    write_ids: dict[str, int] = field(default_factory=dict)
    source: str = ""

    def ids(self, role: str) -> list[int]:
        """The class ids of ``role``."""
        code = ROLES.index(role)
        return sorted(i for i, r in self.roles.items() if r == code)

    def lookup(self) -> np.ndarray:
        """(max id + 1,) uint8 role of every class id up to the largest defined (unknown where undefined)."""
        table = np.zeros(max(self.roles) + 1, np.uint8)
        for i, r in self.roles.items():
            table[i] = r
        return table


def _table(name: str, rows: list[tuple[int, str, str]], source: str,
           colors: dict[tuple[int, int, int], int] | None = None, write: dict[str, str] | None = None) -> LabelSet:
    roles = {i: ROLES.index(r) for i, _, r in rows}
    names = {i: n for i, n, _ in rows}
    by_name = {n: i for i, n, _ in rows}
    return LabelSet(name, roles, names, colors or {}, {k: by_name[v] for k, v in (write or {}).items()}, source)


# -- Cityscapes (cityscapesscripts/helpers/labels.py): name, id, trainId, role, colour ---------------------
_CITYSCAPES = [
    ("unlabeled", 0, 255, "unknown", (0, 0, 0)), ("ego vehicle", 1, 255, "unknown", (0, 0, 0)),
    ("rectification border", 2, 255, "unknown", (0, 0, 0)), ("out of roi", 3, 255, "unknown", (0, 0, 0)),
    ("static", 4, 255, "unknown", (0, 0, 0)), ("dynamic", 5, 255, "unknown", (111, 74, 0)),
    ("ground", 6, 255, "ground", (81, 0, 81)), ("road", 7, 0, "ground", (128, 64, 128)),
    ("sidewalk", 8, 1, "ground", (244, 35, 232)), ("parking", 9, 255, "ground", (250, 170, 160)),
    ("rail track", 10, 255, "ground", (230, 150, 140)), ("building", 11, 2, "building", (70, 70, 70)),
    ("wall", 12, 3, "unknown", (102, 102, 156)), ("fence", 13, 4, "unknown", (190, 153, 153)),
    ("guard rail", 14, 255, "unknown", (180, 165, 180)), ("bridge", 15, 255, "unknown", (150, 100, 100)),
    ("tunnel", 16, 255, "unknown", (150, 120, 90)), ("pole", 17, 5, "unknown", (153, 153, 153)),
    ("polegroup", 18, 255, "unknown", (153, 153, 153)), ("traffic light", 19, 6, "unknown", (250, 170, 30)),
    ("traffic sign", 20, 7, "unknown", (220, 220, 0)), ("vegetation", 21, 8, "unknown", (107, 142, 35)),
    ("terrain", 22, 9, "ground", (152, 251, 152)), ("sky", 23, 10, "sky", (70, 130, 180)),
    ("person", 24, 11, "unknown", (220, 20, 60)), ("rider", 25, 12, "unknown", (255, 0, 0)),
    ("car", 26, 13, "unknown", (0, 0, 142)), ("truck", 27, 14, "unknown", (0, 0, 70)),
    ("bus", 28, 15, "unknown", (0, 60, 100)), ("caravan", 29, 255, "unknown", (0, 0, 90)),
    ("trailer", 30, 255, "unknown", (0, 0, 110)), ("train", 31, 16, "unknown", (0, 80, 100)),
    ("motorcycle", 32, 17, "unknown", (0, 0, 230)), ("bicycle", 33, 18, "unknown", (119, 11, 32)),
    # lane lines: the newest labels.py (trainId 19), painted on the road
    ("dashed", 34, 19, "ground", (119, 66, 32)), ("solid", 35, 19, "ground", (119, 66, 32)),
    ("solid solid", 36, 19, "ground", (119, 66, 32)), ("dashed-solid", 37, 19, "ground", (119, 66, 32)),
    ("solid-dashed", 38, 19, "ground", (119, 66, 32)), ("yellow dashed", 39, 19, "ground", (119, 119, 32)),
    ("yellow solid", 40, 19, "ground", (119, 119, 32)), ("yellow solid solid", 41, 19, "ground", (119, 119, 32)),
    ("yellow dashed dashed", 42, 19, "ground", (119, 119, 32)),
    ("yellow dashed-solid", 43, 19, "ground", (119, 119, 32)),
    ("yellow solid-dashed", 44, 19, "ground", (119, 119, 32)), ("boundary", 45, 19, "ground", (66, 119, 32)),
]
_CS_SOURCE = "cityscapesscripts/helpers/labels.py (github.com/mcordts/cityscapesScripts)"
_CS_WRITE = {"building": "building", "sky": "sky", "ground": "road", "unknown": "unlabeled", "tree": "vegetation",
             "car": "car"}


def _cityscapes() -> LabelSet:
    rows = [(i, n, r) for n, i, _, r, _ in _CITYSCAPES]
    colors: dict[tuple[int, int, int], int] = {}
    for _n, i, _, _, c in _CITYSCAPES:
        colors.setdefault(c, i)  # shared colours (void classes, pole/polegroup) share a role too
    return _table("cityscapes", rows, _CS_SOURCE, colors, _CS_WRITE)


def _cityscapes_train() -> LabelSet:
    rows: dict[int, tuple[int, str, str]] = {}
    colors: dict[tuple[int, int, int], int] = {}
    for n, _, t, r, c in _CITYSCAPES:
        if t != 255 and t not in rows:  # the first label of a train id names it (labels.py's inverse rule)
            rows[t] = (t, "lane line" if t == 19 else n, r)
            colors.setdefault(c, t)
    rows[255] = (255, "ignore", "unknown")
    return _table("cityscapes-train", sorted(rows.values()), _CS_SOURCE + ", trainId", colors,
                  {**_CS_WRITE, "unknown": "ignore"})


# -- ADE20K SceneParsing (objectInfo150.txt): id -> name; roles of the classes that are not unknown -------
_ADE_NAMES = (
    "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed", "windowpane", "grass", "cabinet",
    "sidewalk", "person", "earth", "door", "table", "mountain", "plant", "curtain", "chair", "car", "water",
    "painting", "sofa", "shelf", "house", "sea", "mirror", "rug", "field", "armchair", "seat", "fence", "desk",
    "rock", "wardrobe", "lamp", "bathtub", "railing", "cushion", "base", "box", "column", "signboard",
    "chest of drawers", "counter", "sand", "sink", "skyscraper", "fireplace", "refrigerator", "grandstand",
    "path", "stairs", "runway", "case", "pool table", "pillow", "screen door", "stairway", "river", "bridge",
    "bookcase", "blind", "coffee table", "toilet", "flower", "book", "hill", "bench", "countertop", "stove",
    "palm", "kitchen island", "computer", "swivel chair", "boat", "bar", "arcade machine", "hovel", "bus",
    "towel", "light", "truck", "tower", "chandelier", "awning", "streetlight", "booth", "television receiver",
    "airplane", "dirt track", "apparel", "pole", "land", "bannister", "escalator", "ottoman", "bottle", "buffet",
    "poster", "stage", "van", "ship", "fountain", "conveyer belt", "canopy", "washer", "plaything",
    "swimming pool", "stool", "barrel", "basket", "waterfall", "tent", "bag", "minibike", "cradle", "oven",
    "ball", "food", "step", "tank", "trade name", "microwave", "pot", "animal", "bicycle", "lake", "dishwasher",
    "screen", "blanket", "sculpture", "hood", "sconce", "vase", "traffic light", "tray", "ashcan", "fan", "pier",
    "crt screen", "plate", "monitor", "bulletin board", "shower", "radiator", "glass", "clock", "flag",
)
_ADE_ROLES = {
    "building": ("building", "house", "skyscraper", "hovel", "tower"),
    "sky": ("sky",),
    "ground": ("floor", "road", "grass", "sidewalk", "earth", "water", "sea", "rug", "field", "sand", "path",
               "runway", "river", "dirt track", "land", "swimming pool", "lake"),
}
_ADE_SOURCE = "objectInfo150.txt (github.com/CSAILVision/sceneparsing), ids 1-150, 0 = other"


def _ade20k() -> LabelSet:
    role_of = {n: r for r, names in _ADE_ROLES.items() for n in names}
    rows = [(0, "other", "unknown")] + [(i + 1, n, role_of.get(n, "unknown")) for i, n in enumerate(_ADE_NAMES)]
    return _table("ade20k", rows, _ADE_SOURCE, None,
                  {"building": "building", "sky": "sky", "ground": "road", "unknown": "other", "tree": "tree",
                   "car": "car"})


# -- Mapillary Vistas v1.2 (config.json, labels in order: id = index) -------------------------------------
_MAPILLARY = [
    ("Bird", "unknown", (165, 42, 42)), ("Ground Animal", "unknown", (0, 192, 0)),
    ("Curb", "ground", (196, 196, 196)), ("Fence", "unknown", (190, 153, 153)),
    ("Guard Rail", "unknown", (180, 165, 180)), ("Barrier", "unknown", (90, 120, 150)),
    ("Wall", "unknown", (102, 102, 156)), ("Bike Lane", "ground", (128, 64, 255)),
    ("Crosswalk - Plain", "ground", (140, 140, 200)), ("Curb Cut", "ground", (170, 170, 170)),
    ("Parking", "ground", (250, 170, 160)), ("Pedestrian Area", "ground", (96, 96, 96)),
    ("Rail Track", "ground", (230, 150, 140)), ("Road", "ground", (128, 64, 128)),
    ("Service Lane", "ground", (110, 110, 110)), ("Sidewalk", "ground", (244, 35, 232)),
    ("Bridge", "unknown", (150, 100, 100)), ("Building", "building", (70, 70, 70)),
    ("Tunnel", "unknown", (150, 120, 90)), ("Person", "unknown", (220, 20, 60)),
    ("Bicyclist", "unknown", (255, 0, 0)), ("Motorcyclist", "unknown", (255, 0, 100)),
    ("Other Rider", "unknown", (255, 0, 200)), ("Lane Marking - Crosswalk", "ground", (200, 128, 128)),
    ("Lane Marking - General", "ground", (255, 255, 255)), ("Mountain", "unknown", (64, 170, 64)),
    ("Sand", "ground", (230, 160, 50)), ("Sky", "sky", (70, 130, 180)), ("Snow", "ground", (190, 255, 255)),
    ("Terrain", "ground", (152, 251, 152)), ("Vegetation", "unknown", (107, 142, 35)),
    ("Water", "ground", (0, 170, 30)), ("Banner", "unknown", (255, 255, 128)), ("Bench", "unknown", (250, 0, 30)),
    ("Bike Rack", "unknown", (100, 140, 180)), ("Billboard", "unknown", (220, 220, 220)),
    ("Catch Basin", "ground", (220, 128, 128)), ("CCTV Camera", "unknown", (222, 40, 40)),
    ("Fire Hydrant", "unknown", (100, 170, 30)), ("Junction Box", "unknown", (40, 40, 40)),
    ("Mailbox", "unknown", (33, 33, 33)), ("Manhole", "ground", (100, 128, 160)),
    ("Phone Booth", "unknown", (142, 0, 0)), ("Pothole", "ground", (70, 100, 150)),
    ("Street Light", "unknown", (210, 170, 100)), ("Pole", "unknown", (153, 153, 153)),
    ("Traffic Sign Frame", "unknown", (128, 128, 128)), ("Utility Pole", "unknown", (0, 0, 80)),
    ("Traffic Light", "unknown", (250, 170, 30)), ("Traffic Sign (Back)", "unknown", (192, 192, 192)),
    ("Traffic Sign (Front)", "unknown", (220, 220, 0)), ("Trash Can", "unknown", (140, 140, 20)),
    ("Bicycle", "unknown", (119, 11, 32)), ("Boat", "unknown", (150, 0, 255)), ("Bus", "unknown", (0, 60, 100)),
    ("Car", "unknown", (0, 0, 142)), ("Caravan", "unknown", (0, 0, 90)), ("Motorcycle", "unknown", (0, 0, 230)),
    ("On Rails", "unknown", (0, 80, 100)), ("Other Vehicle", "unknown", (128, 64, 64)),
    ("Trailer", "unknown", (0, 0, 110)), ("Truck", "unknown", (0, 0, 70)), ("Wheeled Slow", "unknown", (0, 0, 192)),
    ("Car Mount", "unknown", (32, 32, 32)), ("Ego Vehicle", "unknown", (120, 10, 10)),
    ("Unlabeled", "unknown", (0, 0, 0)),
]
_MAPILLARY_SOURCE = ("Mapillary Vistas v1.2 config.json (66 labels, 65 = unlabeled), as in "
                     "mask2former/data/datasets/register_mapillary_vistas.py (github.com/facebookresearch/Mask2Former)")


def _mapillary() -> LabelSet:
    rows = [(i, n, r) for i, (n, r, _) in enumerate(_MAPILLARY)]
    colors = {c: i for i, (_, _, c) in enumerate(_MAPILLARY)}
    return _table("mapillary", rows, _MAPILLARY_SOURCE, colors,
                  {"building": "Building", "sky": "Sky", "ground": "Road", "unknown": "Unlabeled",
                   "tree": "Vegetation", "car": "Car"})


BUILTIN = {"cityscapes": _cityscapes, "cityscapes-train": _cityscapes_train, "ade20k": _ade20k,
           "mapillary": _mapillary}
"""The built-in label sets by name (``--label-set``)."""
WRITE_KINDS = ("building", "sky", "ground", "unknown", "tree", "car")
"""What :func:`encode_roles` writes: the four roles, and trees and cars (unknown) as their own classes."""


def read_label_set(path: str | Path) -> LabelSet:
    """A user's label set from a TOML file (see the module doc)."""
    p = Path(path)
    what = f"--label-set {p}"
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CityGeoError(f"{what}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CityGeoError(f"{what}: not a readable TOML label set ({exc})") from None
    unknown_keys = sorted(set(doc) - {"name", *ROLES})
    if unknown_keys:
        raise CityGeoError(f"{what}: unknown key(s) {', '.join(unknown_keys)}; use name, {', '.join(ROLES[1:])} "
                           "and optionally unknown (lists of class ids)")
    roles: dict[int, int] = {}
    for role in ROLES:
        ids = doc.get(role, [])
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise CityGeoError(f"{what}: {role} must be a list of whole class ids, not {ids!r}")
        for i in ids:
            if not 0 <= i <= MAX_CLASS_ID:
                raise CityGeoError(f"{what}: class id {i} of {role} is outside 0..{MAX_CLASS_ID}")
            if i in roles and roles[i] != ROLES.index(role):
                raise CityGeoError(f"{what}: class id {i} is listed as both {ROLES[roles[i]]} and {role}")
            roles[i] = ROLES.index(role)
    if not any(r == BUILDING for r in roles.values()):
        raise CityGeoError(f"{what}: no building class listed; a label set needs building = [ids]")
    name = doc.get("name", p.stem)
    if not any(r == UNKNOWN for r in roles.values()):  # unknown pixels need an id to be written as
        free = 255 if 255 not in roles else next(i for i in range(MAX_CLASS_ID + 1) if i not in roles)
        roles[free] = UNKNOWN
    write = {r: min(i for i, c in roles.items() if c == ROLES.index(r)) for r in ROLES
             if any(c == ROLES.index(r) for c in roles.values())}
    return LabelSet(str(name), roles, {}, {}, write, str(p))


def label_set(name: str | Path) -> LabelSet:
    """A built-in label set by name, or a TOML file's (``--label-set``)."""
    text = str(name)
    if text in BUILTIN:
        return BUILTIN[text]()
    if text.lower().endswith(".toml"):
        return read_label_set(text)
    raise CityGeoError(f"--label-set {text!r}: unknown label set; use {', '.join(BUILTIN)} or a MAP.toml file "
                       "(building = [...], sky = [...], ground = [...])")


def roles_of(labels: np.ndarray, ls: LabelSet, what: str = "label map") -> np.ndarray:
    """(h, w) uint8 role codes of a label map of class ids (h, w), or of colours (h, w, 3) for a set with a
    colour table. Ids the set does not define are unknown; more than :data:`FOREIGN_SHARE` of them is an
    error (another label set)."""
    a = np.asarray(labels)
    if a.ndim == 3:
        a = _ids_from_colors(a, ls, what)
    if a.ndim != 2:
        raise CityGeoError(f"{what}: an image of shape {a.shape}; expected class ids (h, w)")
    if a.dtype.kind == "f" and (not np.isfinite(a).all() or (a != np.round(a)).any()):
        raise CityGeoError(f"{what}: holds fractional values; a label map holds whole class ids")
    a = a.astype(np.int64)
    table = ls.lookup()
    defined = (a >= 0) & (a < len(table))
    known_ids = np.zeros(len(table), bool)
    known_ids[list(ls.roles)] = True
    defined[defined] = known_ids[a[defined]]
    foreign = 1.0 - float(defined.mean()) if a.size else 0.0
    if foreign > FOREIGN_SHARE:
        odd = np.unique(a[~defined])[:5]
        raise CityGeoError(f"{what}: {foreign:.0%} of the pixels hold class ids that label set {ls.name!r} does not "
                           f"define (e.g. {', '.join(str(int(v)) for v in odd)}); is it another label set?")
    out = np.zeros(a.shape, np.uint8)
    out[defined] = table[a[defined]]
    return out


def _ids_from_colors(rgb: np.ndarray, ls: LabelSet, what: str) -> np.ndarray:
    if not ls.colors:
        raise CityGeoError(f"{what}: a colour label map, and label set {ls.name!r} has no colour table; give class "
                           "ids (a single-channel or palette PNG)")
    if rgb.shape[-1] not in (3, 4):
        raise CityGeoError(f"{what}: {rgb.shape[-1]} channels; expected class ids or RGB colours")
    if rgb.shape[-1] == 4:
        rgb = rgb[..., :3]
    code = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2].astype(np.int64)
    keys = np.array([(r << 16) | (g << 8) | b for r, g, b in ls.colors], np.int64)
    vals = np.array(list(ls.colors.values()), np.int64)
    order = np.argsort(keys)
    keys, vals = keys[order], vals[order]
    pos = np.clip(np.searchsorted(keys, code), 0, len(keys) - 1)
    hit = keys[pos] == code
    if hit.mean() < 1.0 - FOREIGN_SHARE:
        raise CityGeoError(f"{what}: {1 - hit.mean():.0%} of the pixels have colours that label set {ls.name!r} does "
                           "not use (a JPEG or a blended visualization?); give class ids (a single-channel or "
                           "palette PNG)")
    return np.where(hit, vals[pos], -1)


def encode_roles(roles: np.ndarray, ls: LabelSet, kinds: np.ndarray | None = None) -> np.ndarray:
    """A label map (h, w) of ``ls``'s class ids from role codes (uint8, :data:`ROLES`); ``kinds`` (optional,
    same shape, index into :data:`WRITE_KINDS`) writes trees and cars as their own classes."""
    r = np.asarray(roles)
    top = max(ls.roles) if ls.roles else 0
    out = np.zeros(r.shape, np.uint8 if top <= 255 else np.uint16)
    for code, role in enumerate(ROLES):
        cid = ls.write_ids.get(role)
        if cid is None:
            cid = ls.write_ids.get("unknown", 0)
        out[r == code] = cid
    if kinds is not None:
        k = np.asarray(kinds)
        for j, kind in enumerate(WRITE_KINDS):
            if kind in ("tree", "car") and kind in ls.write_ids:
                out[k == j] = ls.write_ids[kind]
    return out
