"""Scene editing on the labelled map: remove or keep objects by id or class."""

from .select import EditRequest, select_gaussians

__all__ = ["EditRequest", "select_gaussians"]
