"""Landmarks, tissue depths, the template head, the thin-plate warp and evaluation."""
