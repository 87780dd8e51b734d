"""The GUI tests collect Python's garbage as the workstation does: on the GUI thread, between events (a closed
window's Qt and VTK objects freed mid-paint once crashed the suite), and once after every test."""

from __future__ import annotations

import gc

import pytest


@pytest.fixture(scope="module", autouse=True)
def collect_on_the_gui_thread(qapp):
    from facerecon.gui.collector import GarbageCollector

    collector = GarbageCollector()
    yield collector
    collector.stop()


@pytest.fixture(autouse=True)
def collect_between_tests(qapp):
    yield
    qapp.processEvents()
    gc.collect()
