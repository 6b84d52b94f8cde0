"""The HTML pages of :mod:`avatar.viewer`: a build report, a plain GLB viewer, a batch gallery.

Every page is ONE self-contained file: styles, scripts (three.js, bundled by
``scripts/vendor_three.py``) and data (the GLB as base64, images as ``data:`` URIs) are inline,
so it opens from ``file://`` with no network and no server, and a folder of pages can be moved.
A Content-Security-Policy ``<meta>`` forbids any fetch but ``data:``/``blob:``, so a page can
never reach the network even by mistake. Output is deterministic: the same inputs give the same
string (no timestamps, no random ids; images in a fixed order).

Escaping: text goes through :func:`html.escape`; JSON is embedded in
``<script type="application/json">`` with ``<``, ``>`` and ``&`` written as ``\\u003c`` etc.
(so ``</script>`` can never close the block early); the GLB base64 text cannot contain ``<``.
"""

from __future__ import annotations

import base64
import functools
import html
import importlib.resources
import io
import json
import logging
import math
from collections.abc import Mapping
from typing import Any
from urllib.parse import quote, urlsplit

log = logging.getLogger(__name__)

MISSING = "\u2014"  # an em dash: a value the report does not have
GLB_MAGIC = b"glTF"
DEFAULT_IMAGE_QUALITY = 85
MAX_BYTES_WITHOUT_GLB = 1_000_000  #: a report page without its GLB stays under 1 MB
_ASSETS = "assets"
_THREE_BUNDLE = "vendor/three-viewer.min.js"

#: Scene plan framings whose report opens the 3D view on the face.
FACE_FRAMINGS = ("face_closeup",)

#: Verification renders shown first, in this order; other names follow alphabetically.
RENDER_ORDER = ("front", "front_shaded", "side", "side_shaded", "back", "overlay",
                "face_front", "face_34", "face_profile", "face_jaw_open")

#: The Content-Security-Policy of the report and viewer pages: inline code only, nothing
#: fetched but the page's own data: and blob: URLs (the GLB's texture is decoded into a blob:
#: URL), so even a stray URL in a GLB or report can never reach the network.
CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
       "img-src data: blob:; connect-src data: blob:; base-uri 'none'; form-action 'none'")
#: The gallery's: the same, but thumbnails may also be image files beside it (relative paths,
#: which resolve to file: URLs, or to the page's own origin when the folder is served).
GALLERY_CSP = CSP.replace("img-src data: blob:", "img-src data: blob: 'self' file:")


# -- assets ----------------------------------------------------------------------------------

@functools.cache
def asset_text(name: str) -> str:
    """The text of a file shipped in ``avatar/viewer/assets/`` (cached).

    Args:
        name: file name inside the assets folder, e.g. ``"viewer.js"``.

    Returns:
        Its UTF-8 text.

    Raises:
        FileNotFoundError: the asset is not installed (package data missing, or three.js not
            vendored: run ``python scripts/vendor_three.py``).
    """
    path = importlib.resources.files(__package__).joinpath(_ASSETS, name)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(
            f"viewer asset {name!r} is missing from {path}: reinstall the package, or vendor "
            "three.js with `npm ci --prefix tools/three && python scripts/vendor_three.py`"
        ) from None


@functools.lru_cache(maxsize=1)
def _three_version() -> str:
    """The vendored three.js version ("0.187.0"), or "" when its manifest is missing."""
    try:
        return str(json.loads(asset_text("vendor/three-viewer.json")).get("three", ""))
    except (FileNotFoundError, ValueError):
        return ""


@functools.lru_cache(maxsize=1)
def _three_script() -> str:
    """three.js's licence (as a comment) and the vendored bundle, ready to inline."""
    licence = asset_text("vendor/LICENSE-three.txt").replace("*/", "* /")
    bundle = asset_text(_THREE_BUNDLE)
    if "</script" in bundle.lower():  # vendor_three.py checks this too
        raise ValueError(f"{_THREE_BUNDLE} contains '</script' and cannot be inlined")
    return f"/*! three.js licence:\n{licence}\n*/\n{bundle}"


# -- escaping and encoding ---------------------------------------------------------------------

def _e(value: Any) -> str:
    """``value`` as HTML text, escaped (quotes too, so it is safe in attributes)."""
    return html.escape(str(value), quote=True)


def _jsonable(value: Any) -> Any:
    """``value`` made JSON-safe: non-finite floats -> None, numpy scalars -> Python, tuples ->
    lists, bytes -> a size note, other objects -> ``str``."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(value)} bytes>"
    item = getattr(value, "item", None)  # numpy scalars and 0-d arrays
    if callable(item):
        try:
            return _jsonable(item())
        except (TypeError, ValueError):
            pass
    tolist = getattr(value, "tolist", None)  # numpy arrays
    if callable(tolist):
        return _jsonable(tolist())
    return str(value)


def script_json(value: Any) -> str:
    """JSON text that is safe inside ``<script type="application/json">``.

    ``<``, ``>``, ``&`` and the JavaScript line separators are written as ``\\uXXXX`` escapes
    (valid JSON, and ``</script>`` or ``<!--`` can never appear), keys keep their order.
    """
    text = json.dumps(_jsonable(value), ensure_ascii=False, allow_nan=False,
                      separators=(",", ":"))
    return (text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            .replace("\u2028", "\\u2028").replace("\u2029", "\\u2029"))


def check_glb(glb: bytes) -> bytes:
    """Check that ``glb`` is a binary glTF 2.0 file and return it as ``bytes``.

    Args:
        glb: the file's bytes (``bytes``, ``bytearray`` or ``memoryview``).

    Returns:
        The same bytes.

    Raises:
        ValueError: not bytes, too short, no ``glTF`` magic, a version other than 2, or a
            header length larger than the data (a truncated file).
    """
    if not isinstance(glb, (bytes, bytearray, memoryview)):
        raise ValueError(f"glb must be the bytes of a .glb file, not {type(glb).__name__}")
    data = bytes(glb)
    if len(data) < 20 or data[:4] != GLB_MAGIC:
        raise ValueError("the data is not a GLB (binary glTF) file: it does not start with the "
                         f"'glTF' magic ({len(data)} bytes, starts with {data[:4]!r})")
    version = int.from_bytes(data[4:8], "little")
    length = int.from_bytes(data[8:12], "little")
    if version != 2:
        raise ValueError(f"the GLB is glTF version {version}; only glTF 2.0 is supported")
    if length > len(data):
        raise ValueError(f"the GLB is truncated: its header says {length} bytes, "
                         f"only {len(data)} are given")
    return data


def image_mime(data: bytes) -> str | None:
    """The MIME type of PNG/JPEG/GIF/WebP bytes by their magic number, else None."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "image/gif"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    return None


def _opaque_rgb(data: bytes, mime: str):
    """An opaque PNG decoded to an RGB Pillow image, or None (other formats, transparency,
    undecodable bytes, or no Pillow): only those are worth re-encoding as JPEG."""
    if mime != "image/png":
        return None
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is a dependency of the toolkit
        return None
    try:
        with Image.open(io.BytesIO(data)) as im:
            if "A" in im.getbands() or (im.mode == "P" and "transparency" in im.info):
                return None
            return im.convert("RGB")
    except OSError as exc:  # not decodable: embedded as it is
        log.debug("PNG not re-encoded: %s", exc)
        return None


def _jpeg(image, quality: int) -> bytes:
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=int(quality))
    return out.getvalue()


def encode_images(images: Mapping[str, bytes], quality: int | None,
                  budget: int | None) -> dict[str, tuple[str, bytes]]:
    """The bytes to embed for each image: opaque PNGs re-encoded as JPEG when smaller.

    Args:
        images: name -> image bytes (PNG, JPEG, GIF or WebP).
        quality: the highest JPEG quality to use; None embeds every image as given.
        budget: the most base64 characters all images may take; the JPEG quality steps down
            from ``quality`` (to 40 at the least) until they fit. None: ``quality`` only.

    Returns:
        name -> (mime, bytes), same order as ``images``.

    Raises:
        ValueError: a value is not bytes or not one of the image formats above.
    """
    raw: dict[str, tuple[str, bytes]] = {}
    for name, data in images.items():
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError(f"image {name!r} must be bytes, not {type(data).__name__}")
        data = bytes(data)
        mime = image_mime(data)
        if mime is None:
            raise ValueError(f"image {name!r} is not a PNG, JPEG, GIF or WebP file "
                             f"(starts with {data[:8]!r})")
        raw[name] = (mime, data)
    if quality is None:
        return raw
    decoded = {name: _opaque_rgb(data, mime) for name, (mime, data) in raw.items()}
    steps = [int(quality)] + [q for q in (75, 65, 55, 40) if q < int(quality)]
    out = raw
    for q in steps:
        out = {}
        for name, (mime, data) in raw.items():
            image = decoded[name]
            jpeg = _jpeg(image, q) if image is not None else None
            out[name] = ("image/jpeg", jpeg) if jpeg is not None and len(jpeg) < len(data) \
                else (mime, data)
        size = sum(4 * ((len(data) + 2) // 3) for _, data in out.values())
        if budget is None or size <= budget:
            break
        log.debug("renders take %d base64 bytes at JPEG quality %d (budget %d)", size, q, budget)
    else:
        log.warning("the renders take %d bytes even at JPEG quality %d: the report page "
                    "without its GLB exceeds its size budget", size, steps[-1])
    return out


def data_uri(data: bytes, name: str = "image") -> str:
    """A ``data:`` URI of image bytes (PNG, JPEG, GIF or WebP), embedded as they are.

    Args:
        data: the image file's bytes.
        name: its name, for error messages.

    Raises:
        ValueError: not bytes, or not one of the image formats above.
    """
    ((mime, data),) = encode_images({name: data}, None, None).values()
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def relative_href(href: str, what: str) -> str:
    """A relative link, percent-encoded where needed and escaped for an attribute.

    Raises:
        ValueError: not a string, or an absolute URL/path (a scheme, a host or a leading ``/``),
            which would break when the folder moves or point at the network.
    """
    if not isinstance(href, str) or not href.strip():
        raise ValueError(f"{what} must be a non-empty relative path, not {href!r}")
    parts = urlsplit(href)
    if parts.scheme or parts.netloc or href.startswith(("/", "\\")):
        raise ValueError(f"{what} must be a relative path (like 'photo1/photo1.html'), "
                         f"not {href!r}")
    return _e(quote(href.replace("\\", "/"), safe="/#?=&%~.-_+"))


# -- values ------------------------------------------------------------------------------------

def _get(d: Any, *keys: str) -> Any:
    """``d[k1][k2]...`` or None when a level is missing or not a mapping."""
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


def _number(value: Any) -> float | None:
    """``value`` as a finite float, or None (bools, strings, NaN, missing)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        item = getattr(value, "item", None)
        if not callable(item):
            return None
        try:
            value = item()
        except (TypeError, ValueError):
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None
    value = float(value)
    return value if math.isfinite(value) else None


def _fmt_num(value: Any, digits: int = 3, unit: str = "") -> str:
    """A number with ``digits`` decimals (integers as they are) and a unit, or the dash."""
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}{unit}"
    x = _number(value)
    if x is None:
        return MISSING
    return f"{x:,.{digits}f}{unit}"


def _fmt(value: Any) -> str:
    """Any report value as short escaped text: yes/no, numbers to 4 significant digits,
    lists joined, the dash when missing."""
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    x = _number(value)
    if x is not None:
        return f"{x:.4g}" if abs(x) < 1e5 else f"{x:,.0f}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_fmt(v) for v in value) if value else MISSING
    if isinstance(value, Mapping):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items()) if value else MISSING
    return str(value) if str(value) else MISSING


def _cell(value: Any) -> str:
    """A value as an escaped table cell's content (booleans as pass/fail badges)."""
    if isinstance(value, bool):
        return ('<span class="badge pass">\u2713 yes</span>' if value
                else '<span class="badge fail">\u2717 no</span>')
    text = _fmt(value)
    return f'<span class="none">{MISSING}</span>' if text == MISSING else _e(text)


def _kv_table(rows: list[tuple[str, Any]]) -> str:
    """A two-column table (name, value); an empty list gives the dash."""
    if not rows:
        return f'<p class="none">{MISSING}</p>'
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_cell(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _scalars(d: Any, skip: tuple[str, ...] = ()) -> list[tuple[str, Any]]:
    """The (key, value) pairs of a mapping whose values are not mappings/lists of mappings."""
    if not isinstance(d, Mapping):
        return []
    return [(str(k), v) for k, v in d.items()
            if k not in skip and not isinstance(v, Mapping)
            and not (isinstance(v, (list, tuple)) and any(isinstance(x, Mapping) for x in v))]


# -- page skeleton -----------------------------------------------------------------------------

def _page(title: str, main: str, tail: str, csp: str = CSP) -> str:
    """A whole HTML document: head (``csp``, styles), ``main`` content, then ``tail`` (data
    blocks and scripts, at the end of the body so the DOM exists when they run)."""
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"{csp}\">\n"
            "<meta name=\"generator\" content=\"avatar.viewer\">\n"
            f"<title>{_e(title)}</title>\n<style>\n{asset_text('page.css')}</style>\n"
            f"</head>\n<body>\n<main>\n{main}</main>\n{tail}</body>\n</html>\n")


def _footer(extra: str = "") -> str:
    three = _three_version()
    three_note = f"three.js {_e(three)} (MIT licence)" if three else "three.js (MIT licence)"
    return (f"<footer>Made by avatar{extra} \u00b7 works offline: everything is in this file "
            f"\u00b7 3D view: {three_note}</footer>\n")


def _viewer_section(title: str) -> str:
    """The 3D view and its controls (wired up by viewer.js)."""
    poses = "".join(
        f'<button type="button" data-pose="{p}">{label}</button>'
        for p, label in (("rest", "Rest"), ("arms_up", "Arms up"), ("walk", "Walk"),
                         ("turn_head", "Turn head")))
    return (
        f'<section class="card viewer" id="viewer" aria-label="3D view of {_e(title)}">\n'
        '<div class="stage" id="viewer-stage">'
        '<div class="overlay" id="viewer-status">Loading the 3D model\u2026 '
        '(needs JavaScript and WebGL)</div></div>\n'
        '<div class="controls">\n'
        '<div class="group" id="view-controls"><span class="label">View</span>'
        '<button type="button" data-view="body" class="active">Body</button>'
        '<button type="button" data-view="face" hidden>Face</button></div>\n'
        '<div class="group" id="pose-controls" hidden><span class="label">Pose</span>'
        f'{poses}</div>\n'
        '<div class="group" id="morph-controls" hidden><span class="label">Face</span>'
        '<button type="button" data-face="play">Play expressions</button>'
        '<button type="button" data-face="reset">Neutral</button>'
        '<div class="morphs" id="morph-sliders"></div></div>\n'
        '<p class="hint" id="viewer-info">drag to orbit, scroll to zoom, right-drag to pan</p>\n'
        '</div>\n</section>\n')


def _viewer_tail(b64: str, config: dict) -> str:
    """The data blocks (viewer config, the GLB as base64 text ``b64``) and the scripts of a
    viewer page."""
    return (f'<script type="application/json" id="avatar-viewer-config">{script_json(config)}'
            "</script>\n"
            f'<script type="application/octet-stream" id="avatar-glb">{b64}</script>\n'
            f"<script>\n{_three_script()}\n</script>\n"
            f"<script>\n{asset_text('viewer.js')}</script>\n")


def _check_title(title: Any) -> str:
    if not isinstance(title, str):
        raise ValueError(f"title must be a string, not {type(title).__name__}")
    return title


# -- report sections ---------------------------------------------------------------------------

def _landmark_fields(face: Any) -> list[tuple[str, Any]]:
    """Landmark error fields of the face report (``face`` and one level down, e.g. ``fit``)."""
    out: list[tuple[str, Any]] = []
    if not isinstance(face, Mapping):
        return out
    for key, value in face.items():
        if isinstance(value, Mapping):
            out += [(f"{key}.{k}", v) for k, v in value.items()
                    if ("landmark" in str(k) or str(k).startswith("iod"))
                    and not isinstance(v, Mapping)]
        elif "landmark" in str(key) or str(key).startswith("iod"):
            out.append((str(key), value))
    return out


def _tile(name: str, value: str, note: str = "") -> str:
    note_html = f'<div class="n">{_e(note)}</div>' if note else ""
    return (f'<div class="tile"><div class="k">{_e(name)}</div><div class="v">{_e(value)}</div>'
            f"{note_html}</div>")


def _summary_tiles(report: Mapping) -> str:
    verify, face, mesh = report.get("verify"), report.get("face"), report.get("mesh")
    kp = _get(verify, "keypoints")
    landmark = _get(face, "fit", "landmark_error_iod")
    if landmark is None:
        fields = [v for k, v in _landmark_fields(face) if "error" in k and _number(v) is not None]
        landmark = fields[0] if fields else None
    watertight = _get(mesh, "watertight")
    plan = report.get("plan")
    tiles = [
        _tile("Silhouette IoU", _fmt_num(_get(verify, "silhouette_iou"), 3),
              "front render vs the photo's mask"),
        _tile("Keypoint error", _fmt_num(_get(kp, "median_px"), 1, " px"),
              f"median; mean {_fmt_num(_get(kp, 'mean_px'), 1, ' px')}"),
        _tile("Face landmark error", _fmt_num(landmark, 4),
              "of the inter-ocular distance" if landmark is not None
              else ("no face stage" if face is None else "")),
        _tile("Build time", _fmt_num(_get(report, "timings_s", "total"), 1, " s"), "total"),
        _tile("Mesh", f"{_fmt_num(_get(mesh, 'faces'))} faces",
              MISSING if watertight is None else ("watertight" if watertight is True
                                                  else "NOT watertight")),
        _tile("Framing", _fmt(_get(plan, "framing")), f"view: {_fmt(_get(plan, 'view'))}"),
        _avatar_tile(report),
        _texture_tile(report.get("texture")),
    ]
    return f'<div class="tiles">{"".join(tiles)}</div>\n'


def _avatar_tile(report: Mapping) -> str:
    """Whole body or bust, and where a bust was cut (the dash for a report without the
    ``bust`` entry)."""
    if "bust" not in report:
        return _tile("Avatar", MISSING)
    depth = _number(_get(report, "bust", "depth_below_shoulders_m"))
    if report["bust"] is None:
        return _tile("Avatar", "whole body")
    return _tile("Avatar", "bust", MISSING if depth is None
                 else f"cut {depth:.2f} m below the shoulders")


def _texture_tile(texture: Any) -> str:
    """How much of the surface the photo shows, and the regions completed without it."""
    seen = _number(_get(texture, "seen_fraction"))
    completed = _get(texture, "completed")
    names = sorted(completed) if isinstance(completed, Mapping) else []
    note = ("completed: " + ", ".join(names[:4]) + (f" (+{len(names) - 4})" if len(names) > 4
                                                     else "")) if names else ""
    return _tile("Texture", MISSING if seen is None else f"{100 * seen:.0f}% seen", note)


def _plan_section(plan: Any) -> str:
    stages = _get(plan, "stages")
    rows = []
    skipped = 0
    for stage in stages if isinstance(stages, (list, tuple)) else []:
        if not isinstance(stage, Mapping):
            continue
        run = stage.get("run")
        skipped += run is False
        badge = ('<span class="badge pass">runs</span>' if run is True else
                 '<span class="badge skipped">skipped</span>' if run is False else
                 f'<span class="none">{MISSING}</span>')
        rows.append(f'<tr class="{"is-skipped" if run is False else ""}">'
                    f"<td>{_cell(stage.get('name'))}</td><td>{badge}</td>"
                    f"<td>{_cell(stage.get('reason'))}</td></tr>")
    table = (f"<table><thead><tr><th>Stage</th><th>Runs</th><th>Reason</th></tr></thead>"
             f"<tbody>{''.join(rows)}</tbody></table>" if rows
             else f'<p class="none">{MISSING} (no stages in the report)</p>')
    note = f" \u2014 {skipped} skipped" if skipped else ""
    return (f'<section class="card" id="plan"><h2>Scene plan{note}</h2>'
            f"{_kv_table(_scalars(plan, skip=('stages',)))}{table}</section>\n")


def _verify_section(report: Mapping) -> str:
    verify, face = report.get("verify"), report.get("face")
    kp = _get(verify, "keypoints")
    rows: list[tuple[str, Any]] = [("silhouette IoU", _get(verify, "silhouette_iou"))]
    rows += [(f"keypoints {k}", v) for k, v in _scalars(kp)] or [("keypoints", None)]
    rows += [(f"face {k}", v) for k, v in _landmark_fields(face)] or [
        ("face landmark error", None)]
    extra = _scalars(verify, skip=("silhouette_iou", "keypoints"))
    rows += extra
    return (f'<section class="card" id="verify"><h2>Verification</h2>{_kv_table(rows)}'
            "</section>\n")


def _mesh_section(mesh: Any) -> str:
    rows = _scalars(mesh)
    checks = [v for _, v in rows if isinstance(v, bool)]
    note = ""
    if checks:
        ok = all(checks)
        note = (f' <span class="badge {"pass" if ok else "fail"}">'
                f'{"all checks pass" if ok else "checks failed"}</span>')
    return (f'<section class="card" id="mesh"><h2>Mesh checks{note}</h2>{_kv_table(rows)}'
            "</section>\n")


def _timings_section(timings: Any) -> str:
    if not isinstance(timings, Mapping):
        timings = {}
    rows = [(str(k), _number(v)) for k, v in timings.items()]
    stages = [(k, v) for k, v in rows if k != "total"]
    longest = max((v for _, v in stages if v is not None), default=0.0) or 1.0
    body = []
    for k, v in stages:
        width = 0.0 if v is None else max(0.0, min(100.0, 100.0 * v / longest))
        body.append(f'<tr><td>{_e(k)}</td><td class="num">{_fmt_num(v, 2)}</td>'
                    f'<td class="barcell"><div class="bar" style="width:{width:.1f}%"></div>'
                    "</td></tr>")
    total = next((v for k, v in rows if k == "total"), None)
    if total is not None or body:
        body.append(f'<tr><th>total</th><th class="num">{_fmt_num(total, 2)}</th><th></th></tr>')
    table = (f'<table><thead><tr><th>Stage</th><th class="num">Seconds</th><th></th></tr></thead>'
             f"<tbody>{''.join(body)}</tbody></table>" if body
             else f'<p class="none">{MISSING}</p>')
    return f'<section class="card" id="timings"><h2>Timings</h2>{table}</section>\n'


def _render_key(name: str) -> tuple[int, str]:
    stem = name.rsplit("/", 1)[-1].rsplit(".", 1)[0]
    return (RENDER_ORDER.index(stem) if stem in RENDER_ORDER else len(RENDER_ORDER), name)


def _renders_section(encoded: Mapping[str, tuple[str, bytes]]) -> str:
    figures = []
    for name in sorted(encoded, key=lambda n: _render_key(str(n))):
        mime, data = encoded[name]
        uri = f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"
        wide = " wide" if "jaw_open" in str(name) else ""
        figures.append(f'<figure class="render{wide}"><img src="{uri}" alt="{_e(name)}">'
                       f"<figcaption>{_e(name)}</figcaption></figure>")
    content = (f'<div class="renders">{"".join(figures)}</div>' if figures
               else f'<p class="none">{MISSING} (no renders)</p>')
    return (f'<section class="card" id="renders"><h2>Verification renders</h2>{content}'
            "</section>\n")


def _raw_section(report: Mapping) -> str:
    text = json.dumps(_jsonable(report), indent=2, ensure_ascii=False, allow_nan=False)
    return (f'<section class="card" id="raw"><details><summary>The whole report (JSON)</summary>'
            f"<pre>{_e(text)}</pre></details></section>\n")


# -- public pages ------------------------------------------------------------------------------

def report_html(glb: bytes, report: dict, images: dict[str, bytes], title: str, *,
                image_quality: int | None = DEFAULT_IMAGE_QUALITY,
                max_bytes_without_glb: int | None = MAX_BYTES_WITHOUT_GLB) -> str:
    """One self-contained HTML report of a build: 3D view, checks, renders, timings.

    Args:
        glb: the avatar's GLB file bytes (embedded as base64).
        report: the build report as written to ``NAME.report.json``. Read defensively: a
            missing or malformed field shows "—". Used: ``avatar.name``, ``units``, ``plan``
            (``framing``, ``view``, ..., ``stages`` [{name, run, reason}]), ``mesh`` (checks),
            ``verify.silhouette_iou``, ``verify.keypoints``, ``face`` (None when no face stage;
            its landmark error fields), ``timings_s`` (stage -> seconds, ``total``).
        images: verification renders, file name -> PNG (or JPEG/GIF/WebP) bytes, embedded as
            ``data:`` URIs in a fixed order (front, side, back, overlay, face views, others).
        title: the page's title.
        image_quality: opaque PNG renders are re-encoded as JPEG of this quality (at most)
            when that is smaller; None embeds the bytes as given.
        max_bytes_without_glb: the size the page may have without the GLB's base64: the JPEG
            quality steps down (to 40 at the least) until the renders fit. None: no limit.

    Returns:
        The HTML document (str). The same inputs always give the same string.

    Raises:
        ValueError: ``glb`` is not a GLB 2.0 file, ``report`` is not a dict, an image is not
            an image, or ``title`` is not a string.
    """
    data = check_glb(glb)
    title = _check_title(title)
    if not isinstance(report, Mapping):
        raise ValueError(f"report must be a dict, not {type(report).__name__}")
    if not isinstance(images, Mapping):
        raise ValueError("images must be a dict of file name -> bytes, "
                         f"not {type(images).__name__}")
    name = _get(report, "avatar", "name")
    units = report.get("units")
    preset = _get(report, "avatar", "preset")
    subtitle = " \u00b7 ".join(_e(x) for x in (
        f"avatar {_fmt(name)}", f"preset {_fmt(preset)}", f"units: {_fmt(units)}",
        f"GLB {len(data) / 1e6:.1f} MB"))
    head = (f'<header class="page"><h1>{_e(title)}</h1><p class="subtitle">{subtitle}</p>'
            "</header>\n"
            + _summary_tiles(report) + _viewer_section(title)
            + '<div class="grid2">' + _plan_section(report.get("plan"))
            + _verify_section(report) + "</div>\n"
            + '<div class="grid2">' + _mesh_section(report.get("mesh"))
            + _timings_section(report.get("timings_s")) + "</div>\n")
    rest = _raw_section(report) + _footer()
    # A face close-up opens on the face; other framings on the whole body.
    view = "face" if _get(report, "plan", "framing") in FACE_FRAMINGS else "body"
    config = {"title": title, "kind": "report", "avatar": name, "view": view}
    tail_start = ('<script type="application/json" id="avatar-report">'
                  f"{script_json(report)}</script>\n")
    budget = None
    if max_bytes_without_glb is not None:  # what the page takes without the GLB and renders
        empty = _page(title, head + rest, tail_start + _viewer_tail("", config))
        fixed = len(empty.encode("utf-8"))
        budget = max_bytes_without_glb - fixed - 300 * (len(images) + 1)  # + figure markup
    renders = _renders_section(encode_images(images, image_quality, budget))
    b64 = base64.b64encode(data).decode("ascii")
    return _page(title, head + renders + rest, tail_start + _viewer_tail(b64, config))


def viewer_html(glb: bytes, title: str) -> str:
    """The 3D viewer alone, for any GLB (``avatar view FILE.glb``).

    Args:
        glb: the GLB file bytes (embedded as base64; skinned or not, with or without morph
            targets: the pose and face controls show only what the file supports).
        title: the page's title.

    Returns:
        The HTML document (str), deterministic.

    Raises:
        ValueError: ``glb`` is not a GLB 2.0 file or ``title`` is not a string.
    """
    data = check_glb(glb)
    title = _check_title(title)
    main = (f'<header class="page"><h1>{_e(title)}</h1><p class="subtitle">'
            f"GLB {len(data) / 1e6:.2f} MB</p></header>\n" + _viewer_section(title) + _footer())
    b64 = base64.b64encode(data).decode("ascii")
    return _page(title, main, _viewer_tail(b64, {"title": title, "kind": "viewer"}))


#: The keys of a gallery item (see :func:`gallery_html`).
GALLERY_KEYS = ("key", "source", "status", "error_type", "error", "seconds", "iou",
                "report_href", "thumbnail")


def _gallery_row(index: int, item: Mapping) -> str:
    key = item.get("key")
    if not isinstance(key, str) or not key:
        raise ValueError(f"gallery item {index} needs a non-empty string 'key', got {key!r}")
    status = str(item.get("status") or "unknown")
    source = item.get("source")
    seconds, iou = _number(item.get("seconds")), _number(item.get("iou"))
    thumb = item.get("thumbnail")
    if thumb is None:
        thumb_html = '<div class="nothumb">no image</div>'
    elif isinstance(thumb, str):
        thumb_html = (f'<img class="thumb" src="{relative_href(thumb, f"item {key!r} thumbnail")}"'
                      f' alt="{_e(key)}">')
    else:
        thumb_html = (f'<img class="thumb" src="{data_uri(thumb, f"item {key!r} thumbnail")}"'
                      f' alt="{_e(key)}">')
    href = item.get("report_href")
    photo = _e(key)
    if href:
        link = relative_href(href, f"item {key!r} report_href")
        photo = f'<a href="{link}">{photo}</a>'
        report_cell = f'<a href="{link}">report</a>'
    else:
        report_cell = f'<span class="none">{MISSING}</span>'
    err_type, err = item.get("error_type"), item.get("error")
    err_text = " ".join(str(x) for x in (err_type, err) if x)
    err_html = ""
    if err_type:
        err_html += f'<span class="badge failed">{_e(err_type)}</span> '
    if err:
        err_html += _e(err)
    status_cls = status if status in ("ok", "failed", "skipped") else ""
    source_html = f'<div class="src">{_e(source)}</div>' if source else ""
    cls = " class=\"is-failed\"" if status == "failed" else ""
    return (f'<tr data-index="{index}" data-key="{_e(key)}" data-status="{_e(status)}"{cls}>'
            f'<td class="num" data-sort="{index}">{index + 1}</td>'
            f"<td>{thumb_html}</td>"
            f'<td data-sort="{_e(key)}">{photo}{source_html}</td>'
            f'<td data-sort="{_e(status)}"><span class="badge {status_cls}">{_e(status)}</span>'
            "</td>"
            f'<td class="num" data-sort="{"" if seconds is None else repr(seconds)}">'
            f"{_fmt_num(seconds, 1)}</td>"
            f'<td class="num" data-sort="{"" if iou is None else repr(iou)}">'
            f"{_fmt_num(iou, 3)}</td>"
            f'<td class="err" data-sort="{_e(err_text)}">{err_html or MISSING}</td>'
            f"<td>{report_cell}</td></tr>")


def gallery_html(items: list[dict], title: str) -> str:
    """A batch gallery: one table row per photo, sortable by clicking a column header.

    Args:
        items: one dict per photo, in batch order, with the keys (all but ``key`` optional):

            - ``key`` (str): the item's output name (unique in the batch).
            - ``source`` (str): the input photo's path, shown under the name.
            - ``status`` (str): ``"ok"``, ``"failed"`` or ``"skipped"``.
            - ``error_type`` (str | None): the error family of a failed item
              (e.g. ``"NoPersonError"``); ``error`` (str | None): its message.
            - ``seconds`` (float | None): the item's build time.
            - ``iou`` (float | None): its silhouette IoU (``report["verify"]["silhouette_iou"]``).
            - ``report_href`` (str | None): RELATIVE link to its report page
              (e.g. ``"photo1/photo1.html"``).
            - ``thumbnail`` (bytes | str | None): small PNG/JPEG/GIF/WebP bytes (embedded as a
              ``data:`` URI) or a RELATIVE path to an image beside the gallery.

            Other keys are ignored.
        title: the page's title.

    Returns:
        The HTML document (str), deterministic (rows in the given order).

    Raises:
        ValueError: ``items`` is not a list of dicts, an item has no ``key``, a link is not
            relative, a thumbnail is not an image, or ``title`` is not a string.
    """
    title = _check_title(title)
    if not isinstance(items, (list, tuple)) or not all(isinstance(i, Mapping) for i in items):
        raise ValueError("items must be a list of dicts (see gallery_html's docstring)")
    rows = [_gallery_row(i, item) for i, item in enumerate(items)]
    statuses = [str(i.get("status") or "unknown") for i in items]
    secs = [s for s in (_number(i.get("seconds")) for i in items) if s is not None]
    ious = [s for s in (_number(i.get("iou")) for i in items) if s is not None]
    summary = " \u00b7 ".join([
        f"{len(items)} photos",
        f"{statuses.count('ok')} ok",
        f"{statuses.count('failed')} failed",
        *([f"{statuses.count('skipped')} skipped"] if "skipped" in statuses else []),
        *([f"{statuses.count('pending')} pending"] if "pending" in statuses else []),
        f"total {_fmt_num(sum(secs), 1, ' s') if secs else MISSING}",
        f"mean IoU {_fmt_num(sum(ious) / len(ious), 3) if ious else MISSING}",
    ])

    def th(label: str, key: str | None, kind: str = "text", num: bool = False) -> str:
        cls = ' class="num"' if num else ""
        if key is None:
            return f"<th{cls}>{_e(label)}</th>"
        return (f'<th{cls} data-key="{key}" data-type="{kind}"><button type="button">'
                f"{_e(label)}</button></th>")

    head = "".join([th("#", "index", "number", True), th("Image", None),
                    th("Photo", "key"), th("Status", "status"),
                    th("Time (s)", "seconds", "number", True), th("IoU", "iou", "number", True),
                    th("Error", "error"), th("Report", None)])
    table = (f'<table class="gallery" id="gallery-table"><thead><tr>{head}</tr></thead>'
             f"<tbody>{''.join(rows)}</tbody></table>" if rows else
             f'<table class="gallery" id="gallery-table"><thead><tr>{head}</tr></thead>'
             f'<tbody></tbody></table><p class="none">{MISSING} (no photos)</p>')
    main = (f'<header class="page"><h1>{_e(title)}</h1><p class="subtitle">{_e(summary)}</p>'
            f"</header>\n<section class=\"card\">{table}</section>\n"
            "<footer>Made by avatar \u00b7 click a column header to sort \u00b7 works offline"
            "</footer>\n")
    return _page(title, main, f"<script>\n{asset_text('gallery.js')}</script>\n",
                 csp=GALLERY_CSP)
