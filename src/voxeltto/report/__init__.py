"""Self-contained HTML run reports (images embedded, opens offline)."""

from .html import build_report, loss_curve_svg, write_report

__all__ = ["build_report", "loss_curve_svg", "write_report"]
