"""What several ``ops_*`` modules share: where the PoI panels sit, the job-state fields of a job
slot and the way an operator reports a pipeline error. Registers nothing itself."""
from __future__ import annotations

import functools

from ..pipeline.blender import jobs as blender_jobs
from ..pipeline.core.errors import PoIError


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

    __annotations__ = blender_jobs.slot_properties()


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
