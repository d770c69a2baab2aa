"""Build dist/stripcal.zip for the QGIS plugin repository / "Install from ZIP".

The zip holds one folder, ``stripcal/`` (the name QGIS installs the plugin under), with
metadata.txt, __init__.py, plugin/, ui/, resources/, docs/, README.md and LICENSE (when
present) - no tests, virtual environments, caches or build output. Run from anywhere:
``.venv/bin/python scripts/package.py [--out dist/stripcal.zip]``.
"""

import argparse
import configparser
import os
import sys
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
from plugin.core.atomic import atomic_output  # noqa: E402 - after ROOT is on the path
PLUGIN_NAME = "stripcal"
TOP_FILES = ("metadata.txt", "__init__.py", "README.md", "LICENSE")
TOP_DIRS = ("plugin", "ui", "resources", "docs")
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".hypothesis", ".mypy_cache", ".ruff_cache", ".git", ".venv"}
SKIP_SUFFIXES = (".pyc", ".pyo", ".orig", ".rej", ".swp", "~", ".tmp")


def plugin_files(root=ROOT):
    """(absolute path, path inside the zip) of every file that goes into the package."""
    out = []
    for name in TOP_FILES:
        path = os.path.join(root, name)
        if os.path.isfile(path):
            out.append((path, f"{PLUGIN_NAME}/{name}"))
    for top in TOP_DIRS:
        base = os.path.join(root, top)
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
            for f in sorted(filenames):
                if f.startswith(".") or f.endswith(SKIP_SUFFIXES) or ".tmp-" in f:
                    continue
                path = os.path.join(dirpath, f)
                out.append((path, f"{PLUGIN_NAME}/{os.path.relpath(path, root).replace(os.sep, '/')}"))
    return out


def check_metadata(root=ROOT):
    """Refuse to package without the fields the plugin repository requires."""
    cp = configparser.ConfigParser()
    if not cp.read(os.path.join(root, "metadata.txt"), encoding="utf-8"):
        raise SystemExit("package: metadata.txt is missing")
    general = cp["general"]
    missing = [k for k in ("name", "qgisMinimumVersion", "description", "about", "version", "author", "email",
                           "repository") if not general.get(k)]
    if missing:
        raise SystemExit(f"package: metadata.txt lacks {', '.join(missing)}")
    icon = general.get("icon")
    if icon and not os.path.isfile(os.path.join(root, icon)):
        raise SystemExit(f"package: metadata.txt names the icon {icon}, which does not exist")
    return general["version"]


def build(out_path, root=ROOT):
    version = check_metadata(root)
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    files = plugin_files(root)
    with atomic_output(out_path) as tmp:        # StripCal's one temporary name and atomic write
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            for path, arcname in files:
                zf.write(path, arcname)
    return version, len(files)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(ROOT, "dist", f"{PLUGIN_NAME}.zip"))
    args = parser.parse_args(argv)
    version, n = build(args.out)
    print(f"package: {args.out} (StripCal {version}, {n} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
