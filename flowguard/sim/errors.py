"""Errors of the closed-loop simulation (under :class:`flowguard.errors.FlowguardError`)."""

from __future__ import annotations

from ..errors import FlowguardError, MissingDependencyError


class RenderBackendError(MissingDependencyError):
    """No OpenGL backend could create an offscreen context (MUJOCO_GL=egl/osmesa), so no video."""


class TrackerError(FlowguardError, RuntimeError):
    """The tracker broke its protocol (raised, wrong state shape, non-finite state)."""
