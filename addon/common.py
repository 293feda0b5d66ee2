"""What several ``ops_*`` modules share: where the PoI panels sit, the job-state fields of a job
slot, the way an operator reports a pipeline error, tooltips from the config schema, labels
wrapped to the sidebar's width and output folders that never land in the working folder.
Registers nothing itself."""
from __future__ import annotations

import functools
import re

from ..pipeline.blender import jobs as blender_jobs
from ..pipeline.core.config import setting_spec
from ..pipeline.core.errors import InputError, PoIError

# The 3D viewport sidebar's default width (Blender's UI_SIDEBAR_PANEL_WIDTH) and what a panel's
# label keeps of it: the category tabs, the panel's margins and the label's own padding (px at UI
# scale 1, measured on Blender 3.4's window); the interface font's size in px.
SIDEBAR_WIDTH = 220
SIDEBAR_TEXT_MARGIN = 56
BOX_MARGIN = 12
ICON_WIDTH = 20
UI_FONT_SIZE = 11


class SidebarPanel:
    """Mix-in for the PoI panels: the 3D viewport's sidebar (N), tab "PoI"; each panel sets its
    ``bl_label``, ``bl_idname`` and ``bl_order`` (top to bottom)."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PoI"


class JobSlotProperties:
    """Mix-in for a ``bpy.types.PropertyGroup`` that is a job slot of :mod:`pipeline.blender.jobs`:
    the job state it writes (kind, workdir, pid, state, progress, ...). Blender registers the
    properties of mix-in classes together with the group's own."""

    __annotations__ = {}  # filled below: the slot fields, each with its tooltip


# Tooltips of the job-slot fields (read-only state the job writes; shown where a panel draws them).
_SLOT_DESCRIPTIONS = {
    "kind": "What the background job does (pipeline, Fisher sampling, ...)",
    "workdir": "Folder of the background job: its settings, log, progress and results",
    "pid": "Process id of the background job",
    "host": "Machine the background job runs on",
    "state": "State of the background job: starting, running, done, failed or cancelled",
    "step": "Steps of the background job done so far",
    "total": "Steps of the background job in all",
    "progress": "Share of the background job done",
    "metrics_text": "The background job's latest figures (e.g. the training loss)",
    "eta_text": "Estimated time until the background job ends",
    "message": "The background job's latest message",
    "error": "Why the background job failed",
    "results_loaded": "Whether the finished job's results are in the scene",
}


def _with_descriptions(props: dict, descriptions: dict) -> dict:
    """``bpy.props`` definitions given a ``description`` where they have none."""
    out = {}
    for name, prop in props.items():
        keywords = dict(getattr(prop, "keywords", {}))
        if not keywords.get("description") and name in descriptions:
            keywords["description"] = descriptions[name]
            prop = prop.function(**keywords)
        out[name] = prop
    return out


JobSlotProperties.__annotations__ = _with_descriptions(blender_jobs.slot_properties(), _SLOT_DESCRIPTIONS)


def schema_description(key: str, prefix: str = "", *, short: bool = False) -> str:
    """The config schema's meaning of ``key`` (a config key, or ``refiner_options.<backend>.<option>``)
    as a tooltip (one description per setting), less its references to docs/; ``short``: only its
    first clause, without asides in brackets (nor notes such as "Formerly ...")."""
    meaning = re.sub(r"\s*\(docs/[^)]*\)", "", setting_spec(key).meaning).strip()
    if short:  # the first clause of the first sentence
        meaning = re.sub(r"\s*\([^)]*\)", "", meaning.split(";")[0]).split(". ")[0].strip().rstrip(".")
    text = prefix + meaning
    return text[:1].upper() + text[1:]


# Every property made by schema_property: (the bpy.props definition, its key, its scale, whether
# its description is its own); tests/test_settings_one_source.py compares each with its key.
SCHEMA_PROPERTIES: list = []


def schema_property(prop, key: str, *, scale: float = 1.0, above: float | None = None, prefix: str = "",
                    suffix: str = "", short: bool = False, **keywords):
    """The ``bpy.props`` property ``prop`` (IntProperty, FloatProperty, EnumProperty, StringProperty,
    BoolProperty) of the setting ``key``: its default, hard range and tooltip (``prefix`` +
    the meaning + ``suffix``; a ``description`` keyword replaces it) are the schema's. ``scale``:
    the property's unit per schema unit (radians per degree for an angle). A float key's exclusive
    lower bound (``gt``) becomes ``min = gt + above``, an int key's ``gt + 1``."""
    spec = setting_spec(key)
    own_description = "description" in keywords
    keywords.setdefault("description", schema_description(key, prefix, short=short) + suffix)
    default = spec.default
    if spec.type in (int, float):
        keywords["default"] = spec.type(default * scale) if scale != 1.0 else default
        if spec.min is not None:
            keywords["min"] = spec.type(spec.min * scale)
        if spec.gt is not None:
            if spec.type is float and above is None:
                raise ValueError(f"{key}: a float property of an exclusive bound needs above=")
            keywords["min"] = spec.type((spec.gt + (1 if spec.type is int else above)) * scale)
        if spec.max is not None:
            keywords["max"] = spec.type(spec.max * scale)
    elif default is not None:
        keywords["default"] = default
    made = prop(**keywords)
    SCHEMA_PROPERTIES.append((made, key, scale, own_description))
    return made


def ui_scale(context=None) -> float:
    import bpy

    prefs = getattr(context or bpy.context, "preferences", None)
    return float(getattr(getattr(prefs, "view", None), "ui_scale", 1.0) or 1.0)


def text_width(text: str, scale: float = 1.0) -> float:
    """Width (px) of ``text`` in the interface font at ``scale``, measured with ``blf``."""
    import blf

    size = UI_FONT_SIZE * scale
    try:
        blf.size(0, size)
    except TypeError:  # Blender before 4.0: blf.size(fontid, size, dpi)
        blf.size(0, int(round(size)), 72)
    return blf.dimensions(0, text)[0]


def label_room(context=None, *, icon: bool = False, boxed: bool = False) -> float:
    """Width (px) a label's text has in a PoI panel: the sidebar's width as drawn (the default
    width when there is no sidebar region, e.g. in a script), less margins and the icon."""
    scale = ui_scale(context)
    region = getattr(context, "region", None)
    width = region.width if region is not None and getattr(region, "width", 0) > 1 else SIDEBAR_WIDTH * scale
    return width - scale * (SIDEBAR_TEXT_MARGIN + (ICON_WIDTH if icon else 0) + (BOX_MARGIN if boxed else 0))


def _pieces(word: str, room: float, scale: float) -> list:
    """A word as (text, glue) pieces: whole when it fits a line, else broken after its - _ / .
    (folder and file names); a piece still too long is cut with an ellipsis."""
    if text_width(word, scale) <= room:
        return [(word, " ")]
    out = []
    for i, piece in enumerate(p for p in re.findall(r"[^-_/\\.]*[-_/\\.]?", word) if p):
        while text_width(piece, scale) > room and len(piece) > 2:
            piece = piece[:-2] + "…"
        out.append((piece, " " if i == 0 else ""))
    return out


def wrap_text(text: str, room: float, scale: float = 1.0) -> list:
    """``text`` in lines no wider than ``room`` px: greedy on words, a word longer than a line
    broken after its - _ / . (see :func:`_pieces`)."""
    lines = []
    for paragraph in str(text).splitlines() or [""]:
        line = ""
        for word in paragraph.split():
            for piece, glue in _pieces(word, room, scale):
                candidate = f"{line}{glue}{piece}" if line else piece
                if line and text_width(candidate, scale) > room:
                    lines.append(line)
                    candidate = piece
                line = candidate
        lines.append(line)
    return lines


def wrapped_label(layout, context, text: str, icon: str = "NONE", *, boxed: bool = False):
    """Draw ``text`` as label rows that fit the sidebar (the first row carries the icon)."""
    scale = ui_scale(context)
    room = label_room(context, icon=icon != "NONE", boxed=boxed)
    col = layout.column(align=True)
    for i, line in enumerate(wrap_text(text, room, scale)):
        col.label(text=line, icon=icon if i == 0 else "BLANK1" if icon != "NONE" else "NONE")
    return col


def output_folder(path: str, what: str) -> str:
    """An operator's output folder as an absolute path. A folder relative to the .blend file
    ("//...") in a file never saved has no place: refused instead of writing into the working folder."""
    import os

    import bpy

    if not path:
        raise InputError(None, f"choose a folder for the {what}")
    if path.startswith("//") and not bpy.data.filepath:
        raise InputError(path, f"is relative to the .blend file, which is not saved yet: save the file or "
                               f"choose a folder for the {what}")
    folder = bpy.path.abspath(path)
    if not os.path.isabs(folder):
        raise InputError(path, f"is not an absolute folder: choose a folder for the {what}")
    return folder


def report_poi_errors(execute):
    """Decorate an operator's ``execute``: a :class:`PoIError` becomes an ERROR report and
    ``{'CANCELLED'}`` (a script calling the operator sees RuntimeError, as for any error report)."""

    @functools.wraps(execute)
    def wrapper(self, context):  # two named arguments: Blender checks an execute's signature
        try:
            return execute(self, context)
        except PoIError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}

    return wrapper
