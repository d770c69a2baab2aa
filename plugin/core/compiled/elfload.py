"""A relocatable x86-64 ELF object (the kept machine code of objcode.py) loaded into memory of
this process and made executable, in Python: no LLVM (llvmlite's import costs a new process
0.03-0.05 s). Only what LLVM emits for the kept functions is understood (allocated code and
read-only data, the relocations of its large code model and of the default one); anything else
raises Unsupported and the caller loads the object with llvmlite's MCJIT instead."""

import ctypes
import functools
import mmap
import os
import struct
import sys
from collections import namedtuple

_SHT_PROGBITS, _SHT_SYMTAB, _SHT_RELA, _SHT_NOBITS = 1, 2, 4, 8
_SHF_WRITE, _SHF_ALLOC, _SHF_EXECINSTR = 1, 2, 4
#: relocation types: R_X86_64_64, PC32, PLT32, 32, 32S, PC64
_ABS64, _PC32, _PLT32, _ABS32, _ABS32S, _PC64 = 1, 2, 4, 10, 11, 24
_PAGE = mmap.PAGESIZE
_Section = namedtuple("_Section", "name type flags addr offset size link info addralign entsize")
_Symbol = namedtuple("_Symbol", "name info other shndx value size")
_keep = []      # the loaded images: their code is in use for the life of the process


class Unsupported(Exception):
    """The object holds what this loader does not handle (or this is not Linux x86-64)."""


def supported():
    """True on Linux x86-64, the system this loader knows."""
    return sys.platform.startswith("linux") and os.uname().machine == "x86_64"


@functools.lru_cache(maxsize=1)
def _process():
    """This process's symbols (the executable and the libraries it loaded), errno kept."""
    return ctypes.CDLL(None, use_errno=True)


def process_symbol(name):
    """The address of the symbol ``name`` in this process (Python's C API, the C library), or
    None."""
    try:
        return ctypes.addressof(ctypes.c_char.in_dll(_process(), name))
    except ValueError:
        return None


def load(data, names):
    """{name: address} of the functions ``names`` (global symbols) of the ELF object ``data``,
    loaded, relocated and made executable (read-only data read-only). Unsupported when it holds
    writable data, a relocation type not listed above, or a symbol this process lacks."""
    if not supported():
        raise Unsupported("not Linux x86-64")
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1 or struct.unpack_from("<H", data, 18)[0] != 62:
        raise Unsupported("not a little-endian 64-bit x86-64 ELF object")
    sections = _sections(data)
    loaded = [k for k, s in enumerate(sections)
              if s.flags & _SHF_ALLOC and s.size and s.type in (_SHT_PROGBITS, _SHT_NOBITS)]
    if any(sections[k].flags & _SHF_WRITE for k in loaded):
        raise Unsupported("writable data")
    at, code_size, size = _layout(sections, loaded)
    image = mmap.mmap(-1, size, prot=mmap.PROT_READ | mmap.PROT_WRITE)
    base = ctypes.addressof(ctypes.c_char.from_buffer(image))
    for k in loaded:
        s = sections[k]
        if s.type == _SHT_PROGBITS:
            image[at[k]:at[k] + s.size] = data[s.offset:s.offset + s.size]
    symtab = next((s for s in sections if s.type == _SHT_SYMTAB), None)
    if symtab is None:
        raise Unsupported("no symbol table")
    strtab = sections[symtab.link]
    symbols = [_Symbol(*struct.unpack_from("<IBBHQQ", data, symtab.offset + 24 * i)) for i in range(symtab.size // 24)]

    def name_of(sym):
        start = strtab.offset + sym.name
        return data[start:data.index(b"\0", start)].decode("ascii")

    def address(sym):
        if sym.shndx == 0:
            found = process_symbol(name_of(sym))
            if found is None:
                raise Unsupported(f"no symbol {name_of(sym)} in this process")
            return found
        if sym.shndx not in at:
            raise Unsupported(f"a symbol in section {sym.shndx}, which is not loaded")
        return base + at[sym.shndx] + sym.value

    for rel in sections:
        if rel.type == _SHT_RELA and rel.info in at:    # not those of sections left out (the unwind tables)
            _relocate(image, base, at[rel.info], data, rel, symbols, address)
    _protect(base, code_size, size)
    found = {name_of(sym): address(sym) for sym in symbols
             if sym.info >> 4 in (1, 2) and sym.shndx and name_of(sym) in names}   # global or weak, defined
    missing = [n for n in names if n not in found]
    if missing:
        raise LookupError(f"the object code has no function {', '.join(missing)}")
    _keep.append(image)
    return found


def _sections(data):
    shoff, = struct.unpack_from("<Q", data, 0x28)
    entsize, count = struct.unpack_from("<HH", data, 0x3A)
    return [_Section(*struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * entsize)) for k in range(count)]


def _layout(sections, loaded):
    """({section: offset in the image}, the code's size in whole pages, the image's size): the
    code first, the read-only data after it on pages of their own."""
    at, end, code_size = {}, 0, 0
    for executable in (True, False):
        for k in loaded:
            if bool(sections[k].flags & _SHF_EXECINSTR) == executable:
                align = max(int(sections[k].addralign), 1)
                end = -(-end // align) * align
                at[k] = end
                end += sections[k].size
        end = -(-end // _PAGE) * _PAGE
        if executable:
            code_size = end
    return at, code_size, max(end, _PAGE)


def _relocate(image, base, target, data, rel, symbols, address):
    """Apply the relocations of section ``rel`` to its section, at ``target`` in the image."""
    for i in range(rel.size // 24):
        offset, info, addend = struct.unpack_from("<QQq", data, rel.offset + 24 * i)
        kind = info & 0xFFFFFFFF
        s, p, where = address(symbols[info >> 32]) + addend, base + target + offset, target + offset
        if kind == _ABS64:
            struct.pack_into("<Q", image, where, s & 0xFFFFFFFFFFFFFFFF)
        elif kind == _PC64:
            struct.pack_into("<q", image, where, s - p)
        elif kind in (_PC32, _PLT32, _ABS32S):
            v = s - p if kind != _ABS32S else s
            if not -2 ** 31 <= v < 2 ** 31:
                raise Unsupported(f"a 32-bit relocation out of range ({v:#x})")
            struct.pack_into("<i", image, where, v)
        elif kind == _ABS32:
            if not 0 <= s < 2 ** 32:
                raise Unsupported(f"a 32-bit relocation out of range ({s:#x})")
            struct.pack_into("<I", image, where, s)
        else:
            raise Unsupported(f"relocation type {kind}")


def _protect(base, code_size, size):
    """The code's pages read and execute, the data's read only."""
    libc = _process()
    libc.mprotect.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    for start, length, prot in ((0, code_size, mmap.PROT_READ | mmap.PROT_EXEC),
                                (code_size, size - code_size, mmap.PROT_READ)):
        if length and libc.mprotect(base + start, length, prot) != 0:
            raise Unsupported(f"mprotect: {ctypes.get_errno()}")
