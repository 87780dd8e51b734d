"""Tool panels as modules (3D Slicer's scripted modules): each is a class found through the Python entry-point
group ``facerecon.modules``; the built-in ones register there too (pyproject.toml), so a package of one's own
adds a panel by declaring an entry point, without touching facerecon::

    [project.entry-points."facerecon.modules"]
    mytool = "mypackage.panel:MyModule"

A module subclasses :class:`Module`: `name`, `title`, `order` (panels are sorted by it) and :meth:`create`,
which builds its widget from the window's shared state and controller.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from PyQt6.QtWidgets import QWidget

if TYPE_CHECKING:
    from facerecon.gui.window import MainWindow

GROUP = "facerecon.modules"


class Module:
    name = "module"
    title = "Module"
    order = 100

    def __init__(self, window: MainWindow) -> None:
        self.window = window
        self.state = window.state
        self.ctl = window.ctl

    def create(self) -> QWidget:  # pragma: no cover - every module overrides it
        raise NotImplementedError


def discover() -> tuple[list[type[Module]], list[str]]:
    """The module classes registered under ``facerecon.modules``, sorted by `order`, and one line per entry
    point that could not be loaded (shown to the user, never a crash)."""
    found, problems, seen = [], [], set()
    for ep in entry_points(group=GROUP):
        if ep.name in seen:
            continue
        seen.add(ep.name)
        try:
            cls = ep.load()
        except Exception as exc:  # a third-party module must not stop the workstation
            problems.append(f"module {ep.name} ({ep.value}) not loaded: {type(exc).__name__}: {exc}")
            continue
        if not (isinstance(cls, type) and issubclass(cls, Module)):
            problems.append(f"module {ep.name} ({ep.value}) is not a facerecon.gui.modules.Module")
            continue
        found.append(cls)
    return sorted(found, key=lambda c: (c.order, c.name)), problems
