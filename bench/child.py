"""Work run in a fresh interpreter so its peak RSS (VmHWM) is its own.

    python -m bench.child correct IN OUT SBET CHUNK   # plugin.core.correction.correct_strip
    python -m bench.child cli COMMAND ARGS...         # plugin.cli.main([COMMAND, ARGS...])

Prints one ``BENCH_RESULT {json}`` line: seconds, peak_rss_kb (VmHWM at the end),
baseline_rss_kb (VmRSS once the libraries are imported, before the work).
"""

import sys
import time

from .common import proc_status_kb, report_child


def _preload():
    """Import what every mode uses, so the baseline holds the libraries."""
    import laspy  # noqa: F401
    import numpy  # noqa: F401
    import scipy.interpolate  # noqa: F401
    from osgeo import osr  # noqa: F401

    from plugin.core.io import trajectory  # noqa: F401


def correct(src, dst, sbet, chunk):
    import numpy as np

    from plugin.core.correction.engine import correct_strip
    from plugin.core.geo.crs import CrsTransformer
    from plugin.core.io.trajectory import read_sbet

    from . import synth

    traj = read_sbet(sbet)
    crs = CrsTransformer(synth.CRS)
    base = proc_status_kb("VmRSS")
    t = time.perf_counter()
    res = correct_strip(src, dst, traj.interpolate, np.asarray, synth.SENSOR_APRIORI, synth.SENSOR_NEW, crs,
                        chunk_size=int(chunk))
    return {"seconds": time.perf_counter() - t, "baseline_rss_kb": base, "peak_rss_kb": proc_status_kb("VmHWM"),
            "n_points": res["n_points"], "n_changed": res["n_changed"]}


def cli(argv):
    from plugin import cli as stripcal_cli

    base = proc_status_kb("VmRSS")
    t = time.perf_counter()
    code = stripcal_cli.main(list(argv))
    if code:
        raise SystemExit(f"plugin.cli {' '.join(argv)} exited with {code}")
    return {"seconds": time.perf_counter() - t, "baseline_rss_kb": base, "peak_rss_kb": proc_status_kb("VmHWM")}


def main(argv):
    _preload()
    mode, rest = argv[0], argv[1:]
    if mode == "correct":
        out = correct(*rest)
    elif mode == "cli":
        out = cli(rest)
    else:
        raise SystemExit(f"bench.child: unknown mode {mode!r} (correct or cli)")
    report_child(out)


if __name__ == "__main__":
    main(sys.argv[1:])
