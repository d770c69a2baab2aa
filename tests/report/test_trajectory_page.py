"""The report's section on the trajectory corrections and the stochastic model."""

import os
import shutil
import subprocess

import numpy as np

from plugin.core.report.context import ControlCheck, ReportContext, TrajectorySeries, VarianceRow
from plugin.core.report.pages import write_report


def _series(rng, name, k, constant=False):
    t = np.zeros(1) if constant else np.linspace(0.0, 2.0 * (k - 1), k)
    n = t.size
    pos = np.cumsum(rng.normal(0, 0.004, (n, 3)), axis=0)
    att = np.cumsum(rng.normal(0, 0.0006, (n, 3)), axis=0)
    return TrajectorySeries(strip=name, time_s=t, position_m=pos, position_sigma_m=np.full((n, 3), 0.006),
                            attitude_deg=att, attitude_sigma_deg=np.full((n, 3), 0.0008),
                            components=["east", "north", "up", "roll", "pitch", "heading"])


def test_the_corrections_are_plotted_per_strip_with_the_variance_components(tmp_path):
    rng = np.random.default_rng(3)
    series = [_series(rng, f"strip_{k + 1:02d}", 14) for k in range(5)] + [_series(rng, "strip_06", 1, True)]
    vcs = [VarianceRow(f"points of strip_{k + 1:02d} on tie planes", 20000 + k, 19000.0 + k, 1.0 + 0.01 * k, True, 0.4)
           for k in range(6)] + [VarianceRow("trajectory attitude prior", 300, 4.0, 1.0, False)]
    checks = [ControlCheck("CP24", 0.5, 1121, 5, 0.0040, 0.98, 0.0021, 0.6),
              ControlCheck("hall roof", 42.5, 573, 5, -0.0512, -12.5, 0.0300, 5.2)]
    ctx = ReportContext(project="trajectory", software={"StripCal": "0.1.0"}, trajectory_corrections=series,
                        variance_components=vcs, stochastic_notes=["Tie planes cannot see a common shift."],
                        control_checks=checks)
    out = tmp_path / "r.pdf"
    base = write_report(tmp_path / "empty.pdf", ReportContext(project="trajectory", software={"StripCal": "0.1.0"}))
    n = write_report(out, ctx)
    assert n >= base + 2            # six strips at four per page
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", "-layout", str(out), "-"], capture_output=True, text=True).stdout
        for needle in ("Trajectory corrections and the stochastic model", "Variance components", "sigma factor",
                       "1 (kept)", "strip_06: attitude", "strip_01: position", "common shift",
                       "Trajectory corrections and the stochastic model (continued)", "Control planes",
                       "hall roof", "-5.1", "-12.5", "0.0300"):
            assert needle in text, needle
    pages = os.environ.get("STRIPCAL_REPORT_PAGES")  # render for a visual check
    if pages and shutil.which("pdftoppm"):
        os.makedirs(pages, exist_ok=True)
        subprocess.run(["pdftoppm", "-png", "-r", "60", str(out), os.path.join(pages, "t")], check=True)
