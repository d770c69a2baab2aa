"""apply: the production step - a finished calibration applied to (other) strips."""

import os

from ...core.io.staging import OutputStaging
from ..calibration_file import read_calibration, sensor_from_json
from ..inputs import input_files, load_inputs, require
from ..stages import correct_all, corrected_names, correction_warnings


NAME = "apply"
HELP = "apply a calibration.json to strips: re-georeference every point, write corrected LAS/LAZ"


def run(cfg, progress):
    require(cfg, "calibration", "strips", "trajectory", "out")
    notes = []
    doc = read_calibration(cfg["calibration"], notes)      # validated before any output exists
    apriori = doc["sensor_apriori"]
    names = corrected_names(cfg["strips"], cfg)    # two inputs onto one output: refused before any work
    # the strips were georeferenced with the calibration's a priori model unless told otherwise
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        inputs = load_inputs(cfg, progress.sub(0.0, 0.2), points=False, describe=False)
        inputs.sensor = sensor_from_json(apriori)
        st.refuse_existing([os.path.join("corrected", names[p])
                            for p in dict.fromkeys(s.path for s in inputs.strips)])   # before the work
        reports = []
        paths = correct_all(cfg, inputs, doc["sensor_estimated"], st, progress.sub(0.2, 1.0), reports=reports)
    final = [st.final(os.path.relpath(p, st.staging)) for p in paths]
    warnings = list(inputs.warnings)
    for r in reports:
        warnings += correction_warnings(r, cfg)
    return {"command": NAME, "out": st.out_dir, "outputs": {"corrected": final}, "warnings": warnings,
            "notes": notes + list(st.notes),
            "files": [{k: r[k] for k in ("name", "n_points", "n_changed", "n_outside", "offset_changed", "offsets",
                                         "method", "kernel")}
                      for r in reports]}


def summary(result):
    lines = ["corrected:"] + ["  " + p for p in result["outputs"]["corrected"]]
    return "\n".join(lines + [f"warning: {w}" for w in result.get("warnings", [])])
