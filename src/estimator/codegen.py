"""Generated C code for the stage functions, compiled once and cached.

What a prototype showed: C generated for the whole-horizon NLP does not scale (499 MB of C at
N = 800 that gcc did not finish). The NLP here is already assembled from small per-stage
functions (``gnssmocap.estimator.assembly``): for each stage, the value, the value and
gradient/Jacobian nonzeros, the Hessian(-of-Lagrangian) nonzeros and the residual Jacobian
used by the filter's marginalisation. Those few functions are what is generated: C whose size
depends on the terms and the sensor set, never on the horizon. gcc builds one shared library
per stage; ``casadi.external`` loads them, and the assembled NLP maps them over the horizon
exactly as it maps the in-process SX functions.

Cache. A stage library is keyed by the SHA-256 of: the serialised CasADi expression graphs of
its functions (which encode the term, its mode, the sensor set's placement, the Hessian mode —
anything that changes the code), the CasADi version, the compiler's version and the flags.
A changed structure therefore rebuilds exactly the stages whose code changed; an unchanged one
is loaded (``dlopen``) in milliseconds. The horizon or window length is deliberately *not* part
of a stage key, because the generated code does not depend on it: the filter's windows of every
length and the smoother share one set of libraries. (The exported solver of
``gnssmocap export-solver`` is keyed by the whole structure, window length included.)

Location: ``$GNSSMOCAP_CACHE`` or ``~/.cache/gnssmocap``, subfolder ``codegen/``; each entry
``<key>/`` holds the C source, the library and ``meta.json``. Entries are written to a
temporary folder and renamed, so concurrent runs never load a half-written library.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

from gnssmocap.errors import InputError

#: -O1: on the dynamics Hessian (4,800 SX instructions) -O2 compiled 2.3x slower for 4 %
#: faster code (benchmarks/codegen.py measures both)
DEFAULT_FLAGS = ("-O1", "-fPIC", "-shared")


def default_cache_dir() -> Path:
    root = os.environ.get("GNSSMOCAP_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "gnssmocap") / "codegen"


@dataclass(frozen=True)
class CodegenOptions:
    """Where and how generated code is built.

    cache_dir: folder of the cache (default ``default_cache_dir()``).
    compiler: C compiler (default ``$CC`` or ``gcc``). flags: compiler flags.
    jobs: compiler processes in parallel when several stages need building.
    """

    cache_dir: Path | None = None
    compiler: str | None = None
    flags: tuple[str, ...] = DEFAULT_FLAGS
    jobs: int = 2
    #: no compiler, or a compiler error: in-process functions and a note in the report
    #: (the default ``solver_options.codegen``) instead of an error (``--codegen``)
    fallback: bool = False
    #: say on stderr when stages are being compiled (a first run with a structure)
    progress: bool = False

    def cache_key(self) -> tuple:
        """What selects the compiled code (the problem cache of ``estimate.prepare_problem``)."""
        return ("codegen", str(self.resolved_cache()), self.resolved_compiler(), self.flags)

    def resolved_cache(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else default_cache_dir()

    def resolved_compiler(self) -> str:
        return self.compiler or os.environ.get("CC", "gcc")

    def functions(self, derivs) -> tuple[dict, dict]:
        """Compiled (built or cached) functions for the stages ``derivs`` of an NLP, and the
        report as a dict (``AssembledNLP(functions=...)``)."""
        externals, rep = compiled_functions(derivs, self)
        return externals, rep.as_dict()


@dataclass
class CodegenReport:
    """What one ``compile_nlp`` did: stages built (with gcc time) and stages loaded from cache.

    c_bytes and compile_s count the stages built in this call only."""

    built: dict[str, float] = field(default_factory=dict)  # stage -> compile seconds
    loaded: list[str] = field(default_factory=list)
    hash_s: float = 0.0  # computing the stage keys
    compile_s: float = 0.0
    load_s: float = 0.0
    c_bytes: int = 0
    keys: dict[str, str] = field(default_factory=dict)
    fallback: str = ""  # why in-process functions are used instead (empty: compiled)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


_COMPILER_VERSION: dict[str, str] = {}
_LOADED: dict[str, list] = {}


def compiler_version(compiler: str) -> str:
    if compiler not in _COMPILER_VERSION:
        exe = shutil.which(compiler)
        if exe is None:
            raise InputError(f"--codegen needs a C compiler: {compiler!r} is not on PATH (set CC)")
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, check=False)
        _COMPILER_VERSION[compiler] = (out.stdout.splitlines() or [compiler])[0]
    return _COMPILER_VERSION[compiler]


def stage_functions(d) -> list[ca.Function]:
    """The functions of one stage that are generated (see the module docstring)."""
    from gnssmocap.estimator.assembly import residual_jacobian_function

    funs = [d.f_val, d.f_grad, d.f_hess]
    if d.stage.kind in ("cost", "robust", "constraint"):
        funs.append(residual_jacobian_function(d.stage))
    return funs


def hash_functions(h, funs: list[ca.Function]):
    """Feed the functions' names and serialised expression graphs into the hash ``h``."""
    for f in funs:
        h.update(f.name().encode())
        h.update(f.serialize().encode())
    return h


#: stage keys by the identity of their functions (kept alive here): a smoother's later passes
#: rebuild problems from mostly the same (cached) stage functions, whose serialisation is what
#: the key costs
_KEYS: dict = {}


def stage_key(funs: list[ca.Function], opts: CodegenOptions) -> str:
    memo = (tuple(id(f) for f in funs), opts.resolved_compiler(), tuple(opts.flags))
    hit = _KEYS.get(memo)
    if hit is not None and all(a is b for a, b in zip(hit[0], funs)):
        return hit[1]
    key = _stage_key(funs, opts)
    _KEYS[memo] = (list(funs), key)
    while len(_KEYS) > 256:
        _KEYS.pop(next(iter(_KEYS)))
    return key


def _stage_key(funs: list[ca.Function], opts: CodegenOptions) -> str:
    h = hashlib.sha256()
    h.update(f"casadi {ca.__version__}\n".encode())
    comp = opts.resolved_compiler()
    h.update(f"{comp} {compiler_version(comp)} {' '.join(opts.flags)}\n".encode())
    return hash_functions(h, funs).hexdigest()[:24]


def _lib_name(key: str) -> str:
    return f"libgm_{key}.so"


def generate_c(funs: list[ca.Function], directory: Path, name: str, with_header: bool = True) -> Path:
    """Write ``name.c`` (and ``name.h``) with the given functions; returns the C file."""
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": with_header, "casadi_real": "double", "casadi_int": "long long int"})
    for f in funs:
        cg.add(f)
    directory.mkdir(parents=True, exist_ok=True)
    cg.generate(str(directory) + os.sep)
    return directory / f"{name}.c"


def compile_c(sources: list[Path], out: Path, opts: CodegenOptions, extra: tuple[str, ...] = ()) -> float:
    """gcc the sources into a shared library; returns the wall time. Raises EstimateFailed on
    a compiler error (with its first lines)."""
    from gnssmocap.errors import EstimateFailed

    comp = opts.resolved_compiler()
    cmd = [comp, *opts.flags, *map(str, sources), "-o", str(out), "-lm", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        first = "; ".join(res.stderr.strip().splitlines()[:3])
        raise EstimateFailed(f"compiling generated code failed ({' '.join(cmd)}): {first}")
    return time.perf_counter() - t0


def _build_entry(funs: list[ca.Function], key: str, cache: Path, opts: CodegenOptions, stage: str) -> tuple[float, int]:
    """Generate + compile one stage into ``cache/key`` atomically; returns (gcc s, C bytes)."""
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=cache))
    try:
        c_file = generate_c(funs, tmp, "stage", with_header=False)
        nbytes = c_file.stat().st_size
        dt = compile_c([c_file], tmp / _lib_name(key), opts)
        meta = {
            "stage": stage,
            "functions": [f.name() for f in funs],
            "casadi": ca.__version__,
            "compiler": f"{opts.resolved_compiler()} ({compiler_version(opts.resolved_compiler())})",
            "flags": list(opts.flags),
            "c_bytes": nbytes,
            "compile_s": round(dt, 3),
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        final = cache / key
        try:
            os.rename(tmp, final)
        except OSError:  # another process finished the same entry first: use theirs
            shutil.rmtree(tmp, ignore_errors=True)
        return dt, nbytes
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def compile_nlp(nlp, opts: CodegenOptions | None = None) -> CodegenReport:
    """Replace the in-process stage functions of an assembled NLP by compiled ones (building
    what the cache lacks) and re-assemble it. Returns what was done."""
    externals, rep = compiled_functions(nlp.derivs, opts or CodegenOptions())
    t0 = time.perf_counter()
    nlp.use_functions(externals)
    rep.load_s += time.perf_counter() - t0
    return rep


def compiled_functions(derivs, opts: CodegenOptions) -> tuple[dict[int, list[ca.Function]], CodegenReport]:
    """``{stage index: [compiled functions]}`` for the stages ``derivs`` (building what the
    cache lacks, loading the rest), and what was done. With ``opts.fallback`` a missing
    compiler or a compiler error gives ``{}`` (in-process functions) and the reason in
    ``report.fallback`` instead of an error."""
    if not opts.fallback:
        return _compiled_functions(derivs, opts)
    from gnssmocap.errors import EstimateFailed

    try:
        return _compiled_functions(derivs, opts)
    except (InputError, EstimateFailed, OSError) as err:
        rep = CodegenReport()
        rep.fallback = str(getattr(err, "detail", None) or err)
        return {}, rep


#: ``$GNSSMOCAP_CODEGEN``: ``off`` (or 0/false/no) uses in-process functions whatever the
#: configuration says (the test suite: a cold cache would compile every structure it builds)
ENV_SWITCH = "GNSSMOCAP_CODEGEN"


def env_allows_codegen() -> bool:
    return os.environ.get(ENV_SWITCH, "on").strip().lower() not in ("off", "0", "false", "no")


def resolve(codegen, cfg, progress: bool = False):
    """What evaluates the stage functions of an estimate: ``None`` (in-process), a
    ``CodegenOptions`` or an exported solver.

    ``codegen``: None follows ``cfg.solver_options.codegen`` (on by default: compiled, with a
    fallback to in-process functions and a note when no compiler works) unless
    ``$GNSSMOCAP_CODEGEN`` is off; False is in-process; True (or options) compiles and a
    missing compiler is an error (``--codegen``)."""
    if codegen is None:
        if not (cfg.solver_options.codegen and env_allows_codegen()):
            return None
        codegen = CodegenOptions(fallback=True)
    elif codegen is False:
        return None
    elif codegen is True:
        codegen = CodegenOptions()
    if isinstance(codegen, CodegenOptions) and progress and not codegen.progress:
        codegen = dataclasses.replace(codegen, progress=True)
    return codegen


def _compiled_functions(derivs, opts: CodegenOptions) -> tuple[dict[int, list[ca.Function]], CodegenReport]:
    cache = opts.resolved_cache()
    rep = CodegenReport()
    t0 = time.perf_counter()
    todo = []
    plan = []
    for i, d in enumerate(derivs):
        if d.stage.kind == "quadratic":
            continue  # assembled directly from parameters, nothing to generate
        funs = stage_functions(d)
        key = stage_key(funs, opts)
        rep.keys[d.stage.name] = key
        plan.append((i, funs, key))
        if not (cache / key / _lib_name(key)).exists():
            todo.append((funs, key, d.stage.name))
    rep.hash_s = time.perf_counter() - t0
    if todo:
        t1 = time.perf_counter()
        if opts.progress:
            import sys

            print(f"codegen: compiling {len(todo)} stage(s) once (first run with this structure; cached in {cache})",
                  file=sys.stderr, flush=True)
        with ThreadPoolExecutor(max_workers=max(1, opts.jobs)) as pool:
            results = list(pool.map(lambda a: _build_entry(a[0], a[1], cache, opts, a[2]), todo))
        for (_, _, name), (dt, nbytes) in zip(todo, results):
            rep.built[name] = dt
            rep.c_bytes += nbytes
        rep.compile_s = time.perf_counter() - t1
    t2 = time.perf_counter()
    externals = {}
    for i, funs, key in plan:
        lib = cache / key / _lib_name(key)
        hit = _LOADED.get(str(lib))
        if hit is None:  # one set of loaded functions per library and process
            hit = _LOADED[str(lib)] = [ca.external(f.name(), str(lib)) for f in funs]
        externals[i] = hit
        if derivs[i].stage.name not in rep.built:
            rep.loaded.append(derivs[i].stage.name)
    rep.load_s = time.perf_counter() - t2
    return externals, rep
