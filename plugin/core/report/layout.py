"""Page layout for the report: fonts, text wrapping, tables and axes on A4 figures."""

import math
from dataclasses import dataclass

PAGE_W, PAGE_H = 8.27, 11.69  # A4, inches
MARGIN_L = MARGIN_R = 0.75
MARGIN_T, MARGIN_B = 0.85, 0.75
CONTENT_W = PAGE_W - MARGIN_L - MARGIN_R
SANS, MONO = "DejaVu Sans", "DejaVu Sans Mono"
SIZE_TITLE, SIZE_H1, SIZE_H2, SIZE_BODY, SIZE_TABLE, SIZE_SMALL = 22.0, 14.0, 10.5, 9.0, 8.5, 8.0
DIVERGING = "RdBu_r"


# --- text measurement and formatting ------------------------------------------------------
_ADVANCE = {}


def _width_pt(s, size, family=SANS, weight="normal"):
    """Width of s in points: the sum of the glyph advances (measured once per character and
    font), plus 2 % for kerning and hinting."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath

    if not s:
        return 0.0
    table = _ADVANCE.get((family, weight))
    if table is None:
        table = _ADVANCE[(family, weight)] = {"_t2p": TextToPath(),
                                              "_prop": FontProperties(family=family, size=100.0, weight=weight)}
    total = 0.0
    for ch in s:
        w = table.get(ch)
        if w is None:
            w = table[ch] = table["_t2p"].get_text_width_height_descent(f"|{ch}|", table["_prop"], ismath=False)[0] \
                - table["_t2p"].get_text_width_height_descent("||", table["_prop"], ismath=False)[0]
        total += w
    return total * size / 100.0 * 1.02


def _wrap(text, width_in, size, family=SANS, weight="normal"):
    """Greedy word wrap to width_in; words wider than a line break between characters."""
    limit = width_in * 72.0
    out = []
    for para in str(text).split("\n"):
        line = ""
        for word in para.split(" "):
            cand = word if not line else f"{line} {word}"
            if _width_pt(cand, size, family, weight) <= limit:
                line = cand
                continue
            if line:
                out.append(line)
            line = ""
            while _width_pt(word, size, family, weight) > limit and len(word) > 1:
                k = len(word)
                while k > 1 and _width_pt(word[:k], size, family, weight) > limit:
                    k -= 1
                out.append(word[:k])
                word = word[k:]
            line = word
        out.append(line)
    return out


def _esc(s):
    return str(s).replace("$", r"\$")


def _num(v, unit=""):
    """A value in its unit's customary precision; None/NaN as an en dash."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    v = float(v)
    if unit == "deg":
        return f"{v:.5f}"
    if unit == "m":
        return f"{v:.4f}"
    if unit == "cm":
        return _fixed(v, 1)
    if unit == "ppm":
        return f"{v:.1f}"
    if abs(v) >= 1e4:
        return f"{v:,.0f}"
    return f"{v:.4g}"


def _fixed(v, decimals):
    """v with the given decimals, without a negative zero."""
    r = round(float(v), decimals)
    return f"{r + 0.0:.{decimals}f}"


def _s0(v):
    return _num(v) if v is None or not math.isfinite(v) else _fixed(v, 3)


def _cm(stats, key):
    v = stats.get(key) if stats else None
    return _num(None if v is None else 100.0 * v, "cm")


# --- page layout ------------------------------------------------------------------------
@dataclass
class _Col:
    header: str
    width: float  # fraction of the content width
    align: str = "left"
    family: str = SANS


class _Doc:
    """Blocks placed top-down on A4 pages; a block is (height in inches, draw(fig, top_in))."""

    def __init__(self):
        self.pages = []
        self.section = ""
        self.top = 0.0
        self.fresh = True

    # pages
    def new_page(self, heading=None):
        self.pages.append([])
        self.top = PAGE_H - MARGIN_T
        self.fresh = True
        if heading:
            self._put(0.5, lambda fig, y: _heading(fig, y, heading))
            self.fresh = True

    def start_section(self, title):
        self.section = title
        self.new_page(title)

    def space(self):
        return self.top - MARGIN_B

    def _put(self, h, draw):
        self.pages[-1].append((self.top, h, draw))
        self.top -= h
        self.fresh = False

    def place(self, h, draw, keep=0.0):
        """Place a block; a new page first when it (and ``keep`` inches after it) do not fit."""
        if h + keep > self.space() + 1e-9 and not self.fresh:
            self.new_page(f"{self.section} (continued)")
        self._put(min(h, self.space()), draw)

    def gap(self, h=0.12):
        if self.space() > h:
            self.top -= h

    # text
    def subheading(self, text):
        self.place(0.36, lambda fig, y: _text(fig, MARGIN_L, y - 0.08, text, SIZE_H2, weight="bold", va="top"),
                   keep=0.7)

    def paragraph(self, text, size=SIZE_BODY, bullet=False, family=SANS, color="black"):
        indent = 0.18 if bullet else 0.0
        lines = _wrap(text, CONTENT_W - indent, size, family)
        lh = size * 1.38 / 72.0
        i = 0
        while i < len(lines):
            room = max(1, int((self.space() - 0.06) // lh))
            if room < 2 and len(lines) - i > 1 and not self.fresh:
                self.new_page(f"{self.section} (continued)")
                continue
            chunk = lines[i:i + room]
            first = i == 0

            def draw(fig, y, chunk=chunk, first=first):
                if bullet and first:
                    _text(fig, MARGIN_L + 0.04, y, "•", size, va="top", family=family, color=color)
                for k, line in enumerate(chunk):
                    _text(fig, MARGIN_L + indent, y - k * lh, line, size, va="top", family=family, color=color)

            self.place(len(chunk) * lh + 0.06, draw)
            i += len(chunk)

    def table(self, cols, rows, size=SIZE_TABLE):
        """A table with wrapped cells; continues on further pages with the header repeated."""
        widths = [c.width * CONTENT_W for c in cols]
        pad_x, pad_y = 0.05, 0.035
        lh = size * 1.3 / 72.0
        head = [_wrap(c.header, w - 2 * pad_x, size, SANS, "bold") for c, w in zip(cols, widths)]
        head_h = max(len(x) for x in head) * lh + 2 * pad_y
        cells = [[_wrap("" if v is None else v, w - 2 * pad_x, size, c.family) for c, w, v in zip(cols, widths, r)]
                 for r in rows]
        heights = [max(len(x) for x in r) * lh + 2 * pad_y for r in cells]
        i = 0
        if not rows:
            return
        while i < len(rows):
            if head_h + heights[i] > self.space() - 0.02 and not self.fresh:
                self.new_page(f"{self.section} (continued)")
            room = self.space() - 0.05 - head_h
            j, used = i, 0.0
            while j < len(rows) and (used + heights[j] <= room or j == i):
                used += heights[j]
                j += 1
            block = (i, j)

            def draw(fig, y, block=block):
                _draw_table(fig, y, cols, widths, head, cells[block[0]:block[1]], heights[block[0]:block[1]],
                            head_h, lh, pad_x, pad_y, size, zebra_start=block[0])

            self._put(head_h + used + 0.05, draw)
            i = j


def _fig_xy(x, y):
    return x / PAGE_W, y / PAGE_H


def _text(fig, x, y, s, size, ha="left", va="baseline", family=SANS, weight="normal", color="black",
          style="normal"):
    fx, fy = _fig_xy(x, y)
    return fig.text(fx, fy, _esc(s), fontsize=size, ha=ha, va=va, family=family, weight=weight, color=color,
                    style=style)


def _hline(fig, x0, x1, y, lw=0.6, color="0.35"):
    from matplotlib.lines import Line2D

    fig.add_artist(Line2D([x0 / PAGE_W, x1 / PAGE_W], [y / PAGE_H, y / PAGE_H], transform=fig.transFigure,
                          lw=lw, color=color))


def _rect(fig, x, y, w, h, color):
    from matplotlib.patches import Rectangle

    fig.add_artist(Rectangle(_fig_xy(x, y), w / PAGE_W, h / PAGE_H, transform=fig.transFigure,
                             facecolor=color, edgecolor="none", zorder=-1))


def _heading(fig, y, text):
    _text(fig, MARGIN_L, y - 0.3, text, SIZE_H1, weight="bold")
    _hline(fig, MARGIN_L, PAGE_W - MARGIN_R, y - 0.4, lw=1.0, color="0.2")


def _draw_table(fig, y, cols, widths, head, cells, heights, head_h, lh, pad_x, pad_y, size, zebra_start):
    x0 = MARGIN_L
    _rect(fig, x0, y - head_h, CONTENT_W, head_h, "0.86")

    def row(top, lines_per_col, weight):
        x = x0
        for c, w, lines in zip(cols, widths, lines_per_col):
            for k, line in enumerate(lines):
                yy = top - pad_y - k * lh
                if c.align == "right":
                    _text(fig, x + w - pad_x, yy, line, size, ha="right", va="top", family=c.family, weight=weight)
                elif c.align == "center":
                    _text(fig, x + w / 2, yy, line, size, ha="center", va="top", family=c.family, weight=weight)
                else:
                    _text(fig, x + pad_x, yy, line, size, va="top", family=c.family, weight=weight)
            x += w

    row(y, head, "bold")
    top = y - head_h
    _hline(fig, x0, x0 + CONTENT_W, top, lw=0.8)
    for k, (lines, h) in enumerate(zip(cells, heights)):
        if (zebra_start + k) % 2 == 1:
            _rect(fig, x0, top - h, CONTENT_W, h, "0.95")
        row(top, lines, "normal")
        top -= h
    _hline(fig, x0, x0 + CONTENT_W, top, lw=0.8)


def _axes(fig, left, bottom, width, height):
    ax = fig.add_axes([left / PAGE_W, bottom / PAGE_H, width / PAGE_W, height / PAGE_H])
    ax.tick_params(labelsize=SIZE_SMALL)
    return ax


def _label(ax, xlabel=None, ylabel=None, title=None):
    if xlabel:
        ax.set_xlabel(_esc(xlabel), fontsize=SIZE_BODY)
    if ylabel:
        ax.set_ylabel(_esc(ylabel), fontsize=SIZE_BODY)
    if title:
        ax.set_title(_esc(title), fontsize=SIZE_BODY + 0.5, loc="left")


def _plain_ticks(ax, n=4):
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(MaxNLocator(n))
        f = ScalarFormatter(useOffset=False)
        f.set_scientific(False)
        axis.set_major_formatter(f)


def _nice_ceil(v):
    """The next of 1, 2, 2.5, 5 x 10^k at or above v (> 0)."""
    if not v > 0 or not math.isfinite(v):
        return 1.0
    e = 10.0 ** math.floor(math.log10(v))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if m * e >= v * (1 - 1e-9):
            return m * e
    return 10.0 * e
