"""Thin adapters around the numerical solvers dtcbf uses."""

from .qp import QPSolution, solve_qp

__all__ = ["QPSolution", "solve_qp"]
