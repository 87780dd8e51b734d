"""A tool panel from outside facerecon, registered by entry point in a test (test_workstation.py)."""

from PyQt6.QtWidgets import QLabel

from facerecon.gui.modules import Module


class ExtraModule(Module):
    name = "extra"
    title = "Extra (test)"
    order = 90

    def create(self):
        return QLabel(f"an extra panel; the case has {len(self.ctl.case.landmarks)} skull landmarks")
