"""Blender adapters: the only modules that import bpy (lazily, or at the top of modules that only
Blender-side code imports); they build or read scene data and call the bpy-free pipeline."""


def have_bpy() -> bool:
    """Whether this Python can import bpy (a Blender binary or the bpy module)."""
    try:
        import bpy  # noqa: F401
    except ImportError:
        return False
    return True
