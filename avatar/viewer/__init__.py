"""Offline HTML pages for avatars: a build report with a 3D viewer, a plain viewer, a gallery.

Pure functions: they take bytes and dicts and return one HTML string; the only I/O is reading
the assets shipped in ``avatar/viewer/assets/`` (three.js bundled by ``scripts/vendor_three.py``,
the viewer's script and style). Each page is a single self-contained file that opens from
``file://`` with no network and no server (see :mod:`avatar.viewer.pages`).

- :func:`report_html` — the avatar in an orbitable three.js view (poses through the skeleton,
  face morph targets), the verification renders, scene plan, mesh checks, silhouette IoU,
  keypoint/landmark errors and per-stage timings of a build report.
- :func:`viewer_html` — the same 3D viewer for any GLB, without report sections.
- :func:`gallery_html` — a sortable table of a batch: thumbnail, status/error, time, IoU and a
  relative link to each photo's report.

Example::

    from avatar.viewer import report_html
    html = report_html(glb_bytes, report_dict, {"front.png": png_bytes}, title="ryota")
"""

from avatar.viewer.pages import (GALLERY_KEYS, MISSING, check_glb, gallery_html, report_html,
                                 viewer_html)

__all__ = ["GALLERY_KEYS", "MISSING", "check_glb", "gallery_html", "report_html", "viewer_html"]
