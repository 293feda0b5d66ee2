"""Errors that users see: each names the file (or object) and the problem."""
from __future__ import annotations


class PoIError(Exception):
    """Base class for errors reported to users (operators report them, run.py prints them)."""


class InputError(PoIError):
    """Bad input data: the message names the file and what is wrong with it."""

    def __init__(self, path, problem: str):
        self.path = str(path) if path is not None else ""
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class ConfigError(InputError):
    """A bad setting: one line naming the key (``scene.query_every: expected ...``) and, when the
    value came from a file, the file (``c.toml: scene.query_every: ...``)."""

    def __init__(self, key: str, problem: str, path=None):
        self.key = key
        InputError.__init__(self, path, f"{key}: {problem}" if key else problem)


class StageError(PoIError):
    """A pipeline stage cannot run (missing prerequisite, unsupported Blender version, ...)."""
