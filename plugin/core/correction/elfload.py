"""A relocatable x86-64 ELF object (the kept machine code of objcode.py) loaded into memory of
this process and made executable, in Python: no LLVM (llvmlite's import costs a new process
0.03-0.05 s). Only what LLVM emits for the kept functions is understood (allocated code and
read-only data, the relocations of its large code model and of the default one); anything else
raises Unsupported and the caller loads the object with llvmlite's MCJIT instead."""

import ctypes
import mmap
import struct
import sys

_SHT_PROGBITS, _SHT_SYMTAB, _SHT_RELA, _SHT_NOBITS = 1, 2, 4, 8
_SHF_WRITE, _SHF_ALLOC, _SHF_EXECINSTR = 1, 2, 4
#: relocation types: R_X86_64_64, PC32, PLT32, 32, 32S, PC64
_ABS64, _PC32, _PLT32, _ABS32, _ABS32S, _PC64 = 1, 2, 4, 10, 11, 24
_PAGE = mmap.PAGESIZE
_keep = []      # the loaded images: their code is in use for the life of the process


class Unsupported(Exception):
    """The object holds what this loader does not handle (or this is not Linux x86-64)."""


def supported():
    import platform

    return sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")


def process_symbol(name):
    """The address of the symbol ``name`` in this process (the executable and the libraries it
    loaded: Python's C API, the C library), or None."""
    try:
        return ctypes.addressof(ctypes.c_char.in_dll(ctypes.CDLL(None), name))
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
    shoff, = struct.unpack_from("<Q", data, 0x28)
    entsize, count = struct.unpack_from("<HH", data, 0x3A)
    # name, type, flags, addr, offset, size, link, info, addralign, entsize
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * entsize) for k in range(count)]
    loaded = [k for k, s in enumerate(sections) if s[2] & _SHF_ALLOC and s[5] and s[1] in (_SHT_PROGBITS, _SHT_NOBITS)]
    if any(sections[k][2] & _SHF_WRITE for k in loaded):
        raise Unsupported("writable data")
    code = [k for k in loaded if sections[k][2] & _SHF_EXECINSTR]
    rodata = [k for k in loaded if not sections[k][2] & _SHF_EXECINSTR]
    at, end = {}, 0
    for group in (code, rodata):
        for k in group:
            align = max(int(sections[k][8]), 1)
            end = -(-end // align) * align
            at[k] = end
            end += sections[k][5]
        end = -(-end // _PAGE) * _PAGE     # the read-only data on pages of their own
    code_size = (-(-max([at[k] + sections[k][5] for k in code], default=0) // _PAGE)) * _PAGE
    image = mmap.mmap(-1, max(end, _PAGE), prot=mmap.PROT_READ | mmap.PROT_WRITE)
    base = ctypes.addressof(ctypes.c_char.from_buffer(image))
    for k in loaded:
        if sections[k][1] == _SHT_PROGBITS:
            off, size = sections[k][4], sections[k][5]
            image[at[k]:at[k] + size] = data[off:off + size]
    symtab = next((s for s in sections if s[1] == _SHT_SYMTAB), None)
    if symtab is None:
        raise Unsupported("no symbol table")
    strtab = sections[symtab[6]]
    symbols = [struct.unpack_from("<IBBHQQ", data, symtab[4] + 24 * i) for i in range(symtab[5] // 24)]

    def name_of(sym):
        start = strtab[4] + sym[0]
        return data[start:data.index(b"\0", start)].decode("ascii")

    def address(sym):
        shndx = sym[3]
        if shndx == 0:
            found = process_symbol(name_of(sym))
            if found is None:
                raise Unsupported(f"no symbol {name_of(sym)} in this process")
            return found
        if shndx not in at:
            raise Unsupported(f"a symbol in section {shndx}, which is not loaded")
        return base + at[shndx] + sym[4]

    for rel in sections:
        if rel[1] != _SHT_RELA or rel[7] not in at:
            continue            # the relocations of sections not loaded (the unwind tables)
        target = at[rel[7]]
        for i in range(rel[5] // 24):
            offset, info, addend = struct.unpack_from("<QQq", data, rel[4] + 24 * i)
            kind, sym = info & 0xFFFFFFFF, symbols[info >> 32]
            s, p = address(sym) + addend, base + target + offset
            where = target + offset
            if kind == _ABS64:
                struct.pack_into("<Q", image, where, s & 0xFFFFFFFFFFFFFFFF)
            elif kind == _PC64:
                struct.pack_into("<q", image, where, s - p)
            elif kind in (_PC32, _PLT32, _ABS32, _ABS32S):
                v = s - p if kind in (_PC32, _PLT32) else s
                if not (-2 ** 31 <= v < 2 ** 31 if kind != _ABS32 else 0 <= v < 2 ** 32):
                    raise Unsupported(f"a 32-bit relocation out of range ({v:#x})")
                struct.pack_into("<i" if kind != _ABS32 else "<I", image, where, v)
            else:
                raise Unsupported(f"relocation type {kind}")
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mprotect.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    for start, size, prot in ((0, code_size, mmap.PROT_READ | mmap.PROT_EXEC),
                              (code_size, len(image) - code_size, mmap.PROT_READ)):
        if size and libc.mprotect(base + start, size, prot) != 0:
            raise Unsupported(f"mprotect: {ctypes.get_errno()}")
    found = {}
    for sym in symbols:
        if sym[1] >> 4 in (1, 2) and sym[3] and name_of(sym) in names:   # global or weak, defined
            found[name_of(sym)] = address(sym)
    missing = [n for n in names if n not in found]
    if missing:
        raise LookupError(f"the object code has no function {', '.join(missing)}")
    _keep.append(image)
    return found
