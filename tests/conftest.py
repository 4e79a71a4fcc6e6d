"""Shared test set-up."""

import os

# Headless rendering (tests/test_render.py): mujoco picks its GL backend when it is
# first imported, which any test module may do first.
os.environ.setdefault("MUJOCO_GL", "egl")
