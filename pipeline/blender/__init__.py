"""Blender adapters: the only modules that import bpy (lazily); they build or read scene data."""
