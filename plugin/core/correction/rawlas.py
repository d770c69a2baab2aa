"""Uncompressed LAS copied record by record with only X/Y/Z patched (no decoding)."""

import io

import numpy as np

from ..io.las import record_chunks


class _RecordingFile(io.FileIO):
    """The output file; remembers the first OSError of a write (lazrs reports a failed write
    as "Failed to call seek", without the errno that says the disk is full)."""

    error = None

    def write(self, b):
        try:
            return super().write(b)
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise


class _RawChunk:
    """A chunk of LAS point records read as bytes (the laspy chunk's interface used here)."""

    def __init__(self, buf, dtype):
        self.buf = buf
        self.array = buf.view(dtype)
        self.offsets = None
        self.bounds = None

    def __len__(self):
        return len(self.array)


class _RawLas:
    """Uncompressed LAS to uncompressed LAS without decoding: the header, VLRs, point records
    and whatever follows them (EVLRs, waveform packets) are copied byte for byte; the point
    records are read chunk by chunk into numpy (laspy's record dtype), X/Y/Z changed in
    place, written back, and the header's offsets and bounds patched at the end.

    About four times cheaper than laspy's decode and encode (which also recounts the returns)."""

    #: byte positions in the LAS 1.0-1.4 public header block
    OFFSETS_AT, BOUNDS_AT = 155, 179

    def __init__(self, in_path, header, raw):
        self.dtype = header.point_format.dtype()
        self.rec = int(self.dtype.itemsize)
        self.start = int(header.offset_to_point_data)
        self.total = int(header.point_count)
        self.src = open(in_path, "rb")
        self.out = raw
        self.mins = np.full(3, np.iinfo(np.int64).max)
        self.maxs = np.full(3, np.iinfo(np.int64).min)

    def _put(self, b):
        view = memoryview(b).cast("B")
        while len(view):
            n = self.out.write(view)
            view = view[n:]

    def begin(self):
        self.src.seek(0)
        self._put(self.src.read(self.start))

    def chunk_iterator(self, n):
        for buf in record_chunks(self.src, self.start, self.total, self.rec, n):
            yield _RawChunk(buf, self.dtype)

    def write_points(self, chunk):
        a = chunk.array
        if chunk.bounds is not None:   # reported by the blocks that shifted the points
            np.minimum(self.mins, chunk.bounds[0], out=self.mins)
            np.maximum(self.maxs, chunk.bounds[1], out=self.maxs)
        else:
            for i, ax in enumerate("XYZ"):
                v = np.ascontiguousarray(a[ax])   # reductions over the strided field are several times slower
                self.mins[i] = min(self.mins[i], int(v.min()))
                self.maxs[i] = max(self.maxs[i], int(v.max()))
        self._put(chunk.buf)

    def write_part(self, chunk, rows, lo, hi):
        """The records ``rows`` (a slice) of ``chunk``, whose integer X/Y/Z lie within ``lo``,
        ``hi`` (3,), as the blocks that shifted them report."""
        np.minimum(self.mins, lo, out=self.mins)
        np.maximum(self.maxs, hi, out=self.maxs)
        self._put(chunk.buf[rows.start * self.rec:rows.stop * self.rec])

    def close(self, scales, offsets):
        """Copy what follows the point records and patch the header's offsets (the chunks'
        integers are relative to ``offsets``) and bounds."""
        self.src.seek(self.start + self.total * self.rec)
        while True:
            b = self.src.read(1 << 24)
            if not b:
                break
            self._put(b)
        offsets = np.asarray(offsets, dtype=float)
        self.out.seek(self.OFFSETS_AT)
        self._put(offsets.astype("<f8").tobytes())
        if self.total:
            lo = self.mins * scales + offsets
            hi = self.maxs * scales + offsets
            self.out.seek(self.BOUNDS_AT)
            self._put(np.array([hi[0], lo[0], hi[1], lo[1], hi[2], lo[2]], dtype="<f8").tobytes())
        self.src.close()

    def abort(self):
        self.src.close()
