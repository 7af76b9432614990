"""The index page of a --viz folder: one HTML file that shows a run's pictures and what each shows.

A run over a folder writes a picture per image, named by scene and image id; opening them one by one
to find an image or an object is slow. `index.html` shows every picture as a thumbnail that links to
it, with the input image's name and, per object, its colour in the picture, obj_id (and name) and
score. The objects come from the rows the run wrote, not from the workers that drew the pictures
(which may be other processes), so the page says what the results file says. Plain HTML with
relative links and no script: it opens from the folder, or from a copy of it, in any browser.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from .io.outputs import write_atomic
from .viz import Label, colour_for

INDEX_NAME = "index.html"
THUMBNAIL_WIDTH = 320  # px: two or three to a row on a laptop screen

STYLE = (
    "body{font-family:sans-serif;margin:1em}"
    "figure{display:inline-block;vertical-align:top;width:%dpx;margin:0 1em 1.5em 0}"
    "img{width:100%%;border:1px solid #888}"
    "ul{list-style:none;padding:0;margin:.3em 0}"
    ".swatch{display:inline-block;width:.8em;height:.8em;margin-right:.4em;border:1px solid #333}"
) % THUMBNAIL_WIDTH


@dataclass
class Picture:
    """One written picture: its file, the input image it shows, and its objects in drawing order."""

    path: Path
    image: str
    labels: list[Label]


def index_path(folder: str | Path) -> Path:
    return Path(folder) / INDEX_NAME


def _figure(picture: Picture) -> str:
    link = quote(picture.path.name)
    items = "".join(
        f'<li><span class="swatch" style="background:rgb{colour_for(i)}"></span>{html.escape(label.text)}</li>'
        for i, label in enumerate(picture.labels)
    )
    return (f'<figure><a href="{link}"><img src="{link}" alt="{html.escape(picture.image)}" loading="lazy"></a>'
            f"<figcaption><b>{html.escape(picture.image)}</b> ({html.escape(picture.path.name)})"
            f"<ul>{items or '<li>no objects</li>'}</ul></figcaption></figure>")


def write_index(folder: str | Path, title: str, pictures: list[Picture]) -> Path | None:
    """index.html in `folder` for several pictures (the pictures must be in that folder); None, and
    no page, for one picture or none: it needs no index."""
    if len(pictures) < 2:
        return None
    title = html.escape(f"{title}: {len(pictures)} pictures")
    page = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
            f"<style>{STYLE}</style></head>\n<body><h1>{title}</h1>\n"
            + "\n".join(_figure(p) for p in pictures) + "\n</body></html>\n")
    return write_atomic(index_path(folder), page)


def write_run_index(folder: str | Path, title: str, shown: list[tuple[Path, str, list]], names: dict[int, str]) -> Path | None:
    """The index of a run's pictures: `shown` lists (picture, input image name, the rows written
    for it) per image written; those whose picture is there are on the page, each object labelled
    with its row's obj_id and score (and its name from `names`), in the order the picture drew them."""
    pictures = [Picture(Path(path), image, [Label(r.obj_id, r.score, names.get(r.obj_id)) for r in rows])
                for path, image, rows in shown if Path(path).is_file()]
    return write_index(folder, title, pictures)
