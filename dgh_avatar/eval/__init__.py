"""Evaluations that reproduce the paper's tables (deformation: :mod:`dgh_avatar.eval.deformation`)."""
