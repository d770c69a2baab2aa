"""Delimited text tables with a header line, as people and survey software write them: the
encoding, the separator (tab, semicolon, comma or blanks), comment lines and column names
compared without case, units in brackets or punctuation."""

import csv
import os
import re

from ..errors import InputError

#: a line starting with one of these is a comment
COMMENTS = ("#", "%", "//")


def normalise(name):
    """Header name -> key: lower case, units in brackets and non-alphanumerics removed."""
    s = re.sub(r"[\(\[].*?[\)\]]", "", str(name).strip().lower())
    return re.sub(r"[^0-9a-z]", "", s)


def open_text(path):
    """The file opened for reading as text: UTF-8 (a byte-order mark skipped), else Latin-1; a
    file with NUL bytes in its first 4 kB refused (not text)."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if b"\0" in head:
        raise InputError(f"{path}: not a text file (binary bytes in its first 4 kB); give a CSV file with a "
                         "header line, or a LAS/LAZ file with the extension .las or .laz")
    try:
        head.decode("utf-8")
        encoding = "utf-8-sig"
    except UnicodeDecodeError:
        encoding = "latin-1"
    return open(path, encoding=encoding, newline="")


def delimiter(line):
    """The separator a header line uses: tab, semicolon or comma; None for blanks."""
    for d in ("\t", ";", ","):
        if d in line:
            return d
    return None


def cells(line, delimiter):
    """The line's stripped fields (quoted fields as csv reads them)."""
    if delimiter is None:
        return line.split()
    return [c.strip() for c in next(csv.reader([line], delimiter=delimiter))]
