"""report.html: one self-contained page per job, and the batch's index (docs/report.md).

:func:`write_report` writes OUT/report.html of a job (``lvlgpu run``, ``planes``, ``demo``);
:func:`write_batch_report` writes ROOT/report.html, the index of a batch. The 3-D view uses
three.js, vendored under vendor/ (its licence beside it) and carried inside each page.
"""

from lvlgpu.report.index import write_batch_report
from lvlgpu.report.page import POINT_BUDGET, REPORT_NAME, report_html, write_report

__all__ = ["POINT_BUDGET", "REPORT_NAME", "report_html", "write_batch_report", "write_report"]
