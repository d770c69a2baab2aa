"""Compiled functions kept as machine code between processes: numba compiles them once per
machine and source, later processes load the object code without numba: on Linux x86-64 by
elfload.py (no LLVM at all, about 2 ms), elsewhere with llvmlite's MCJIT (about 0.05 s), against
0.33 s for numba's import and cached dispatchers. Only functions with C signatures that
allocate nothing and raise nothing are kept this way (see kernel.py)."""

import hashlib
import os
import sys
import threading

from ..atomic import atomic_write

#: linked into the object code, for the symbols numba's code leaves to numba's own libraries:
#: its GIL helpers as in its helperlib (on the error path of a C callback only), and the
#: destructor call of its reference counting, which views of foreign memory (carray) never
#: reach. {i32}, {i8}: "ptr" (LLVM 15 and later) or a typed pointer
_SUPPORT_IR = """
declare i32 @PyGILState_Ensure()
declare void @PyGILState_Release(i32)
define void @numba_gil_ensure({i32} %state) {
  %s = call i32 @PyGILState_Ensure()
  store i32 %s, {i32} %state
  ret void
}
define void @numba_gil_release({i32} %state) {
  %s = load i32, {i32} %state
  call void @PyGILState_Release(i32 %s)
  ret void
}
define void @NRT_MemInfo_call_dtor({i8} %mi) {
  ret void
}
"""


def _support_ir(llvm):
    opaque = llvm.llvm_version_info[0] >= 15
    return _SUPPORT_IR.replace("{i32}", "ptr" if opaque else "i32*").replace("{i8}", "ptr" if opaque else "i8*")


_lock = threading.Lock()
_engines = []   # the execution engines whose code is in use: kept for the process's life


def _binding():
    import llvmlite.binding as llvm

    llvm.initialize_native_target()
    llvm.initialize_native_asmprinter()
    return llvm


def _target_machine(llvm):
    target = llvm.Target.from_default_triple()
    return target.create_target_machine(cpu=llvm.get_host_cpu_name(), features=llvm.get_host_cpu_features().flatten(),
                                        opt=3, reloc="default", codemodel="jitdefault")


def _host_cpu():
    """The CPU the machine code is compiled for, as text: on Linux x86-64 its model and feature
    flags from /proc/cpuinfo (no LLVM needed to read them), elsewhere LLVM's name and features."""
    from . import elfload

    if elfload.supported():
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                first = fh.read().split("\n\n", 1)[0]
        except OSError:
            first = ""
        facts = [line for line in first.splitlines() if line.split(":")[0].strip() in ("vendor_id", "model name",
                                                                                      "cpu family", "model", "flags")]
        if len(facts) == 5:
            return "\n".join(facts)
    llvm = _binding()
    return llvm.get_host_cpu_name() + "\n" + llvm.get_host_cpu_features().flatten()


def host_key(*parts):
    """A hex key of ``parts`` (bytes or str: the source) and what the machine code depends on:
    the CPU and its features, llvmlite, Python and the platform."""
    import llvmlite

    h = hashlib.sha256()
    for p in (_host_cpu(), llvmlite.__version__, sys.version, sys.platform, *parts):
        h.update(p if isinstance(p, bytes) else str(p).encode("utf-8"))
        h.update(b"\0")
    return h.hexdigest()[:24]


def object_code(ir_modules, names):
    """One object file (bytes) of the LLVM IR texts ``ir_modules`` linked together, each
    module's function ``names[i]`` renamed to the i-th public name (``names``: pairs of the
    compiler's symbol and the name to export)."""
    llvm = _binding()
    mods = [llvm.parse_assembly(text) for text in ir_modules]
    for mod, (symbol, public) in zip(mods, names):
        mod.get_function(symbol).name = public
    for other in mods[1:] + [llvm.parse_assembly(_support_ir(llvm))]:
        mods[0].link_in(other)
    mods[0].verify()
    return _target_machine(llvm).emit_object(mods[0])


def load(data, names):
    """{name: address} of the functions ``names`` in the object code ``data``, and how it was
    loaded ("elf" or "mcjit"); the code stays loaded for the life of the process. Any failure
    raises (the caller compiles instead)."""
    from . import elfload

    with _lock:
        if elfload.supported():
            try:
                return elfload.load(data, names), "elf"
            except elfload.Unsupported:
                pass
        return _mcjit(data, names), "mcjit"


def _mcjit(data, names):
    llvm = _binding()
    engine = llvm.create_mcjit_compiler(llvm.parse_assembly(""), _target_machine(llvm))
    engine.add_object_file(llvm.ObjectFileRef.from_data(data))
    engine.finalize_object()
    found = {n: engine.get_function_address(n) for n in names}
    missing = [n for n, a in found.items() if not a]
    if missing:
        raise LookupError(f"the object code has no function {', '.join(missing)}")
    _engines.append(engine)
    return found


def cache_path(folder, stem, key):
    return os.path.join(folder, f"{stem}-{key}.o")


#: a kept file: this tag, the SHA-256 of the object code, the object code (LLVM does not check
#: what it loads: a damaged file would crash the process, so it is never handed over)
_TAG = b"stripcal object code 2\n"   # 2: the support code linked in


def read_cached(path):
    """The object code kept at ``path``, or None where there is none or it is damaged."""
    try:
        with open(path, "rb") as fh:
            blob = fh.read()
    except OSError:
        return None
    head, digest, data = blob[:len(_TAG)], blob[len(_TAG):len(_TAG) + 32], blob[len(_TAG) + 32:]
    if head != _TAG or hashlib.sha256(data).digest() != digest:
        return None
    return data


def keep(path, data):
    """Keep the object code ``data`` at ``path`` (atomically: a reader sees all of it or
    nothing); False where the folder is not writable (the next process compiles again)."""
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write(path, lambda fh: fh.write(_TAG + hashlib.sha256(data).digest() + data))
    except OSError:
        return False
    return True
