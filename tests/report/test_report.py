"""The PDF report from a realistic synthetic context: pages, pagination, safe writing."""

import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from osgeo import osr

from plugin.core.errors import OutputError
from plugin.core.io.staging import partial_path
from plugin.core.qc import height_difference
from plugin.core.report import context as rc
from plugin.core.report.pages import write_report
from tests.conftest import sha256

E0, N0 = 512000.0, 5231000.0


def _wkt():
    s = osr.SpatialReference()
    s.ImportFromEPSG(32632)
    return s.ExportToWkt()


def _terrain(x, y):
    return 420.0 + 0.03 * (x - E0) + 2.0 * np.sin((y - N0) / 80.0)


def _strip_pair(rng, x0, x1, y0, y1, dz_fn, n=40_000):
    xa, ya = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
    xb, yb = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
    a = np.column_stack([xa, ya, _terrain(xa, ya) + rng.normal(0, 0.02, n)])
    b = np.column_stack([xb, yb, _terrain(xb, yb) - dz_fn(xb, yb) + rng.normal(0, 0.02, n)])
    return a, b


def _roof(d):
    """A gable roof: ridge at 117 m, eaves at 110 m, 35 deg slopes; ground at 100 m."""
    z = 117.0 - np.tan(np.radians(35.0)) * np.abs(d - 12.0)
    return np.where(np.abs(d - 12.0) <= 10.0, z, 100.0)


def _profile(rng, shift_d, shift_z, n=180):
    d = np.sort(rng.uniform(0.0, 24.0, n))
    return np.column_stack([d + shift_d, _roof(d) + shift_z + rng.normal(0, 0.02, n)])


def _rect(cx, cy, w, h, ang):
    c, s = np.cos(ang), np.sin(ang)
    pts = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2.0
    return pts @ np.array([[c, s], [-s, c]]) + [cx, cy]


def example_context(tmpdir, n_pairs=2, n_blunders=14, n_planes=45):
    """A realistic ReportContext from synthetic arrays (QC rasters really computed)."""
    rng = np.random.default_rng(42)
    tmpdir = str(tmpdir)
    wkt = _wkt()
    inputs = []
    for k in range(4):
        p = os.path.join(tmpdir, f"strip_{k + 1:02d}.laz")
        with open(p, "wb") as fh:
            fh.write(rng.bytes(256))
        inputs.append(rc.InputFile(p, "strip", sha256(p), int(rng.integers(800_000, 3_000_000)),
                                   "WGS 84 / UTM zone 32N (EPSG:32632)",
                                   "LAS 1.4 format 6, adjusted standard GPS time"))
    tp = os.path.join(tmpdir, "trajectory_2023-06-14_flight_block_north_processed_final.out")
    with open(tp, "wb") as fh:
        fh.write(rng.bytes(136 * 10))
    inputs.append(rc.InputFile(tp, "trajectory", sha256(tp), note="SBET, 200 Hz, GPS week 2266"))

    qc = []
    for k in range(n_pairs):
        y0 = N0 + 300.0 * k

        def roll_error(x, y, y0=y0):  # a bore-sight roll error: a tilt across the overlap
            return 0.06 + 0.0016 * (y - (y0 + 75.0)) + 0.00004 * (x - E0)

        a, b = _strip_pair(rng, E0, E0 + 700.0, y0, y0 + 150.0, roll_error)
        tb = os.path.join(tmpdir, f"qc_{k}_before.tif")
        sb = height_difference(a, b, 4.0, tb, wkt)
        a2, b2 = _strip_pair(rng, E0, E0 + 700.0, y0, y0 + 150.0, lambda x, y: 0.002 + 0 * x)
        ta = os.path.join(tmpdir, f"qc_{k}_after.tif")
        sa = height_difference(a2, b2, 4.0, ta, wkt)
        qc.append(rc.QcPair(f"strip_{k + 1:02d}", f"strip_{k + 2:02d}", tb, ta, sb, sa))

    params = [
        rc.ParameterRow("bore-sight roll", "deg", 0.0, 0.04215, 0.00041, 102.8, True),
        rc.ParameterRow("bore-sight pitch", "deg", 0.0, -0.02877, 0.00063, -45.7, True),
        rc.ParameterRow("bore-sight heading", "deg", 0.0, 0.00412, 0.00390, 1.1, False),
        rc.ParameterRow("range bias", "m", 0.0, 0.0512, 0.0021, 24.4, True),
        rc.ParameterRow("scan-angle offset", "deg", 0.0, 0.0, fixed=True,
                        reason="one degree of freedom with the bore-sight roll; held at its a priori value"),
        rc.ParameterRow("lever arm x", "m", 0.12, 0.12, fixed=True, reason="by the user"),
        rc.ParameterRow("lever arm y", "m", -0.05, -0.05, fixed=True, reason="by the user"),
        rc.ParameterRow("lever arm z", "m", -0.31, -0.31, fixed=True, reason="by the user"),
        rc.ParameterRow("range scale", "ppm", 0.0, 0.0, fixed=True, reason="by the user"),
    ]
    names = ["boresight_roll", "boresight_pitch", "boresight_heading", "range_bias",
             "strip_dz[1]", "strip_dz[2]", "strip_dz[3]", "strip_dz[4]"]
    m = rng.normal(size=(len(names), len(names) + 3))
    cov = m @ m.T + np.diag(np.linspace(0.5, 2.0, len(names)))
    cov[3, 4:] += 2.5
    cov[4:, 3] += 2.5
    cov += np.eye(len(names)) * 3.0
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)

    planes = []
    for k in range(n_planes):
        cx, cy = E0 + rng.uniform(50, 650), N0 + rng.uniform(20, 300 * n_pairs + 100)
        slope = float(rng.choice([0.0, 2.0, 25.0, 35.0, 42.0])) + float(rng.uniform(0, 3))
        planes.append(rc.PlaneFootprint(k + 1, _rect(cx, cy, rng.uniform(8, 20), rng.uniform(6, 14),
                                                     rng.uniform(0, np.pi)),
                                        slope, float(rng.uniform(0.01, 0.05)), int(rng.integers(60, 900)),
                                        flagged=k in (3, 17)))
    t = np.linspace(0.0, 1.0, 50)[:, None]
    lines = [rc.FlightLine(f"strip_{k + 1:02d}", np.column_stack([E0 - 50 + 800 * t[:, 0] if k % 2 == 0
                                                                 else E0 + 750 - 800 * t[:, 0],
                                                                 np.full(50, N0 + 75 + 150 * k)]))
             for k in range(4)]
    lines.append(rc.FlightLine("cross_01", np.column_stack([np.full(50, E0 + 350), N0 - 50 + 800 * t[:, 0]])))

    profiles = [rc.SectionProfile("strip_01", _profile(rng, 0.35, 0.06), _profile(rng, 0.0, 0.0), 90.0),
                rc.SectionProfile("strip_02", _profile(rng, -0.35, -0.06), _profile(rng, 0.0, 0.0), 270.0)]
    dref = np.linspace(0, 24, 400)
    blunders = [rc.Blunder(f"strip_{1 + k % 4:02d}", int(rng.integers(0, 2_000_000)), int(rng.integers(1, 45)),
                           float(rng.uniform(3.4, 9.0)) * (1 if k % 3 else -1), float(rng.uniform(0.12, 0.6)))
                for k in range(n_blunders)]
    return rc.ReportContext(
        title="Laser scanner calibration report",
        project="Block Nord 2023 — in-flight bore-sight calibration of the RIEGL-type scanner on D-ABCD",
        description="Calibration flight of 14 June 2023: four parallel strips flown in opposite directions at "
                    "1000 m above ground plus one cross strip, over the town centre and the industrial area.",
        created="2023-06-20 14:02:11",
        software=rc.library_versions(),
        inputs=inputs,
        settings=[("lever arm x, y, z (body frame)", "0.120, −0.050, −0.310 m"),
                  ("mounting roll, pitch, heading", "0.000, 0.000, 180.000 deg"),
                  ("σ position (horizontal / vertical)", "0.05 / 0.08 m"),
                  ("σ attitude (roll, pitch / heading)", "0.005 / 0.008 deg"),
                  ("σ range / scan angle", "0.025 m / 0.00067 deg"),
                  ("plane extraction", "automatic, max σ 0.15 m, ≥ 30 points, ≥ 2 m extent"),
                  ("strip offsets", "vertical offset per strip (z)"),
                  ("QC cell size", "4 m")],
        parameters=params,
        significance_note="two-sided t-test, α = 0.05, critical |t| = 1.96",
        correlation=corr, correlation_names=names,
        sigma0_apriori=1.0, sigma0_aposteriori=1.08, dof=18_412,
        global_test=rc.GlobalTest(21_476.0, 18_035.0, 18_793.0, 0.05, False,
                                  "σ0 slightly above 1: the observation standard deviations are somewhat "
                                  "optimistic (likely the range noise on dark roofs); the estimates are "
                                  "unaffected, their σ are scaled by σ0."),
        iterations=4, converged=True, n_planes=n_planes, n_points=18_600, n_strips=5,
        residuals_before=np.concatenate([rng.normal(0.0, 0.12, 9000), rng.normal(0.18, 0.05, 9600)]),
        residuals_after=rng.standard_t(6, 18_600) * 0.018,
        qc=qc, qc_cell_size_m=4.0,
        cross_section=rc.CrossSection(
            "Section across the ridge of the building at E 512 310, N 5 231 120 (1 m wide, across strips "
            "strip_01 and strip_02).", profiles, np.column_stack([dref, _roof(dref)])),
        planes=planes, flight_lines=lines, plane_colour="slope",
        crs_name="WGS 84 / UTM zone 32N (EPSG:32632)",
        blunders=blunders,
        rejected_by_strip=[(f"strip_{k + 1:02d}", sum(b.strip == f"strip_{k + 1:02d}" for b in blunders),
                            int(rng.integers(40_000, 90_000))) for k in range(4)],
        plane_flags=[(4, "fit σ 0.13 m near the 0.15 m limit: possibly two roof faces"),
                     (18, "seen by one strip only after rejections; kept with a warning")],
        warnings=["Bore-sight roll and scan-angle offset are one degree of freedom (R_x(ω) r_s(θ) = r_s(θ − ω)): "
                  "the scan-angle offset is held at its a priori value and the roll absorbs it. Report the roll "
                  "as 'roll minus scan-angle offset'.",
                  "Bore-sight heading is weakly determined (σ 0.0039 deg): few sloped planes seen along the "
                  "flight direction. Fly a cross strip over pitched roofs to improve it.",
                  "strip_04: 3.2 % of its points lie outside the trajectory coverage and were left unchanged."],
    )


def _pdf_pages(path):
    data = open(path, "rb").read()
    return len(re.findall(rb"/Type\s*/Page[^s]", data))


def test_report_has_the_expected_pages(tmp_path):
    ctx = example_context(tmp_path)
    out = tmp_path / "out" / "report.pdf"
    out.parent.mkdir()
    n = write_report(out, ctx)
    # title; parameters; correlations + sigma0; histograms; QC (table + first pair, second pair);
    # cross-section; planes; warnings
    assert n == 9
    assert _pdf_pages(out) == 9
    assert out.stat().st_size > 50_000
    assert os.listdir(out.parent) == ["report.pdf"]
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", "-layout", str(out), "-"], capture_output=True, text=True).stdout
        for needle in ("Calibration parameters", "Correlations and variance test", "Residuals at the tie planes",
                       "Overlap height differences", "Cross-section through a roof", "Tie planes and flight lines",
                       "Warnings and rejected observations", "page 9 of 9", "bore-sight roll", "0.04215",
                       inputs_hash(ctx)[:16]):
            assert needle in text, needle
    pages = os.environ.get("STRIPCAL_REPORT_PAGES")  # render for a visual check: pdftoppm -png -r 60
    if pages and shutil.which("pdftoppm"):
        os.makedirs(pages, exist_ok=True)
        shutil.copy(out, os.path.join(pages, "report.pdf"))
        subprocess.run(["pdftoppm", "-png", "-r", "60", str(out), os.path.join(pages, "p")], check=True)


def inputs_hash(ctx):
    return ctx.inputs[0].sha256


def test_long_tables_continue_on_further_pages(tmp_path):
    ctx = example_context(tmp_path, n_pairs=2, n_blunders=120, n_planes=200)
    ctx.warnings = ctx.warnings * 6
    out = tmp_path / "long.pdf"
    n = write_report(out, ctx)
    assert _pdf_pages(out) == n
    # the second pair needs a second QC page; 120 blunder rows at ~0.18 in two more pages
    assert n >= 8 + 1 + 2
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", "-layout", str(out), "-"], capture_output=True, text=True).stdout
        assert "Overlap height differences (continued)" in text
        assert "Warnings and rejected observations (continued)" in text
        assert f"page {n} of {n}" in text
        for b in ctx.blunders:  # every rejected observation is listed
            assert f"{b.point:,}" in text
        # and how many each strip's are, of its observations
        assert "By strip" in text
        for name, k, m in ctx.rejected_by_strip:
            assert re.search(rf"{name}\s+{k:,}\s+{m:,}\s+{100.0 * k / m:.2f} %", text), name


def test_sparse_context_still_gives_every_section(tmp_path):
    ctx = rc.ReportContext(project="empty", software={"StripCal": "0.1.0"})
    out = tmp_path / "sparse.pdf"
    assert write_report(out, ctx) == 8
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", str(out), "-"], capture_output=True, text=True).stdout
        assert "No cross-section" in text and "No overlapping strip pair" in text


def test_disk_full_leaves_no_partial_report(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    os.symlink("/dev/full", partial_path(out / "report.pdf"))  # every write fails with ENOSPC
    with pytest.raises(OutputError, match="disk full"):
        write_report(out / "report.pdf", rc.ReportContext())
    assert os.listdir(out) == []


def test_cancel_leaves_no_partial_report(tmp_path):
    from plugin.core.errors import Cancelled
    from plugin.core.progress import Progress

    class StopAfterTwoPages(Progress):
        pages = 0

        def report(self, fraction, message):
            self.pages += 1

        def is_canceled(self):
            return self.pages >= 2

    prog = StopAfterTwoPages()
    with pytest.raises(Cancelled):
        write_report(tmp_path / "r.pdf", rc.ReportContext(), progress=prog)
    assert prog.pages == 2 and os.listdir(tmp_path) == []


def test_a_missing_raster_leaves_no_partial_report(tmp_path):
    ctx = example_context(tmp_path, n_pairs=1)
    os.remove(ctx.qc[0].after_tif)
    out = tmp_path / "r.pdf"
    with pytest.raises(OutputError, match="cannot read the QC raster"):
        write_report(out, ctx)
    assert not out.exists() and not (tmp_path / ".r.pdf.partial").exists()


def test_report_uses_no_pyplot_and_no_global_state(tmp_path):
    import sys

    from tests.conftest import ROOT as root

    code = ("import sys, matplotlib; before = dict(matplotlib.rcParams)\n"
            "from plugin.core.report.context import ReportContext\n"
            "from plugin.core.report.pages import write_report\n"
            f"write_report({str(tmp_path / 'x.pdf')!r}, ReportContext())\n"
            "assert 'matplotlib.pyplot' not in sys.modules\n"
            "assert dict(matplotlib.rcParams) == before\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=root))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "x.pdf").stat().st_size > 10_000


def test_rejected_by_strip_counts_each_strips_share():
    """The report's by-strip table: each strip's rejected and all observations (a strip without
    observations left out), in the strips' order."""
    from types import SimpleNamespace

    from plugin.workflow.reporting import rejected_by_strip

    strips = [SimpleNamespace(name=n) for n in ("strip_01", "strip_02", "strip_03", "strip_04")]
    res = SimpleNamespace(point_strip=np.array([0, 0, 0, 1, 1, 3, 3, 3, 3]),
                          rejected=np.array([1, 0, 0, 0, 0, 1, 1, 0, 0], bool))
    assert rejected_by_strip(res, SimpleNamespace(strips=strips)) == [("strip_01", 1, 3), ("strip_02", 0, 2),
                                                                      ("strip_04", 2, 4)]
