"""``gnssmocap export-solver``: a directory with the generated C of one problem structure, a
plain-C assembler of the NLP over the horizon, a Makefile, the built library, a JSON manifest
and a README (docs/codegen.md). ``ExportedSolver`` is the loader: ``gnssmocap estimate --solver-dir``
runs on such a directory alone (its configuration and its compiled library; nothing is
generated or compiled).

Contents of an exported directory (see the README written into it):

- ``gnssmocap_stages.c/.h``: CasADi-generated stage functions, named ``gm_<stage>_<role>``
  (role ``f`` value, ``g`` value + gradient or Jacobian nonzeros, ``h`` Hessian nonzeros,
  ``rj`` residual + dense Jacobian).
- ``gnssmocap_dispatch.c/.h``: the table of stages the assembler calls.
- ``gnssmocap_nlp.c/.h``: objective, gradient, constraints, Jacobian and Hessian triplets
  assembled over the horizon from the index tables in ``problem.bin``.
- ``problem.bin``: the index tables (which variables and parameters every stage instance
  reads), for the smoother's horizon N or the filter's steady-state window (L + 1 instants,
  with the arrival prior).
- ``example.c``: evaluates the NLP at a point (x.bin, p.bin) and prints JSON.
- ``Makefile`` (and ``build.sh``): plain gcc; ``libgnssmocap_solver.so`` and ``example`` are
  built at export time.
- ``manifest.json``: layouts of variables and parameters, bounds, units, structure hash,
  versions, flags, the full estimator configuration.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator.codegen import CodegenOptions, compile_c, compiler_version, generate_c, hash_functions, stage_functions

FORMAT = "gnssmocap-solver"
FORMAT_VERSION = 1
LIBRARY = "libgnssmocap_solver.so"
KIND_CODE = {"cost": 0, "scalar": 1, "quadratic": 2, "constraint": 3, "robust": 4}
_C_DIR = Path(__file__).with_name("c")

UNITS = {"p": ("m", "position of the sensor in L (local ENU)"),
         "v": ("m/s", "velocity of the sensor in L"),
         "q": ("1", "orientation q_LS, unit quaternion, Hamilton, scalar first"),
         "bw": ("rad/s", "gyroscope bias in the sensor frame"),
         "ba": ("m/s^2", "accelerometer bias in the sensor frame (one per sensor, constant)")}


#: per-instant extra states (``layout.Layout``) as the manifest describes them
EXTRA_UNITS = {"gnss_err": ("m", "GNSS position error of the fix at the instant, in L (gnss.error_model = markov)")}

#: constant extra states (the body calibration's unknowns, ``estimator.calibration``) by name prefix
CONSTANT_UNITS = {
    "body": ("m", "segment lengths (calibrate.lengths = on), in the order of 'names'; prior: parameter block length_prior "
                  "(values, then sigmas)"),
    "mount": ("rad", "rotation-vector correction phi of the sensor's mount, q_BS = exp(phi) * q_BS0, segment frame "
                     "(calibrate.mounts = on); prior: parameter block mount_prior (mean, sigma), one row per sensor"),
    "mount_r": ("m", "position correction dr of the sensor's place on its segment, r_B_S = r0 + dr, segment frame "
                     "(calibrate.mounts = on); prior: parameter block mount_position_prior (mean, sigma), one row per sensor"),
}


def stage_hash(funs: list[ca.Function]) -> str:
    """The structure of one stage: SHA-256 of its functions' serialised expression graphs."""
    return hash_functions(hashlib.sha256(), funs).hexdigest()


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """The same SX function under another name (exported symbols carry a ``gm_`` prefix)."""
    args = f.sx_in()
    return ca.Function(name, args, f.call(args), {"cse": True})


def _stage_functions(d) -> list[ca.Function]:
    """The generated functions of one stage, named after the stage (``<stage>_<role>``).

    Stages built from one function share its derivative functions and their names (the
    calibration's length and mount priors are one quadratic prior); the exported library
    holds every stage's code under its own stage's name, so no two symbols collide and a
    stage's hash does not depend on which stage was derived first in a process."""
    out = []
    for f in stage_functions(d):
        name = f"{d.stage.name}_{f.name().rsplit('_', 1)[1]}"
        out.append(f if f.name() == name else _renamed(f, name))
    return out


def _stage_entries(problems) -> list[tuple]:
    """Unique stages over the problems: (stage, derivs, functions, hash), in first-seen order."""
    seen: dict[str, tuple] = {}
    for prob in problems:
        for d in prob.nlp.derivs:
            funs = [] if d.stage.kind == "quadratic" else _stage_functions(d)
            h = stage_hash(funs) if funs else "quadratic"
            if d.stage.name in seen:
                if seen[d.stage.name][3] != h:
                    raise AssertionError(f"stage {d.stage.name} differs between the exported problems")
                continue
            seen[d.stage.name] = (d.stage, d, funs, h)
    return list(seen.values())


def write_problem_bin(nlp, path: Path, code_index: dict[str, int]) -> None:
    """The index tables of one assembled NLP in the format gnssmocap_nlp.c reads."""
    with open(path, "wb") as fh:
        fh.write(b"GMNLP001")
        fh.write(struct.pack("<3q", nlp.n_x, nlp.n_p, len(nlp.derivs)))
        for d in nlp.derivs:
            s = d.stage
            n_out = s.n_out if s.kind == "constraint" else 1
            fh.write(struct.pack("<8q", code_index[s.name], KIND_CODE[s.kind], s.n_inst, s.var_idx.shape[1],
                                 s.par_idx.shape[1], n_out, len(d.jac_rows), len(d.hess_i)))
            for a in (s.var_idx, s.par_idx, d.jac_rows, d.jac_cols, d.hess_i, d.hess_j):
                fh.write(np.ascontiguousarray(a, dtype="<i8").tobytes())
            if s.kind == "constraint":
                fh.write(np.ascontiguousarray(s.lbg, dtype="<f8").tobytes())
                fh.write(np.ascontiguousarray(s.ubg, dtype="<f8").tobytes())


def _dispatch_sources(entries) -> tuple[str, str]:
    h = """/* generated by gnssmocap export-solver: the stages gnssmocap_nlp.c assembles */
#ifndef GNSSMOCAP_DISPATCH_H
#define GNSSMOCAP_DISPATCH_H
#define GM_COST 0
#define GM_SCALAR 1
#define GM_QUADRATIC 2
#define GM_CONSTRAINT 3
#define GM_ROBUST 4
typedef int (*gm_fun)(const double **arg, double **res, long long *iw, double *w, int mem);
typedef int (*gm_work)(long long *sz_arg, long long *sz_res, long long *sz_iw, long long *sz_w);
typedef struct {
    const char *name;
    long long kind;
    gm_fun fval; gm_work fval_work;
    gm_fun fgrad; gm_work fgrad_work;
    gm_fun fhess; gm_work fhess_work;
} gm_stage_code;
extern const gm_stage_code gm_stage_codes[];
extern const long long gm_n_stage_codes;
#endif
"""
    rows = []
    for stage, _, funs, _ in entries:
        if funs:
            f, g, hh = (f"gm_{x.name()}" for x in funs[:3])
            rows.append(f'    {{"{stage.name}", {KIND_CODE[stage.kind]}, {f}, {f}_work, {g}, {g}_work, {hh}, {hh}_work}},')
        else:
            rows.append(f'    {{"{stage.name}", {KIND_CODE[stage.kind]}, 0, 0, 0, 0, 0, 0}},')
    c = ('/* generated by gnssmocap export-solver */\n#include "gnssmocap_stages.h"\n#include "gnssmocap_dispatch.h"\n'
         "const gm_stage_code gm_stage_codes[] = {\n" + "\n".join(rows) + "\n};\n"
         f"const long long gm_n_stage_codes = {len(rows)};\n")
    return h, c


def _layout_manifest(layout, params, calib_lengths: tuple[str, ...] = ()) -> dict:
    per = []
    for s in layout.sensors:
        for f in ("p", "v", "q", "bw"):
            ii = layout.idx(s, f, 0)
            per.append({"sensor": s, "field": f, "offset": int(ii[0]), "size": len(ii), "unit": UNITS[f][0], "meaning": UNITS[f][1]})
    for name, dim in layout.instant_extras:
        ii = layout.idx_extra(name, 0)
        per.append({"extra": name, "offset": int(ii[0]), "size": dim, "unit": EXTRA_UNITS.get(name, ("", ""))[0],
                    "meaning": EXTRA_UNITS.get(name, ("", name))[1]})
    ba = [{"sensor": s, "offset": int(layout.idx(s, "ba")[0]), "size": 3, "unit": UNITS["ba"][0]} for s in layout.sensors]
    const = []
    for name, dim in layout.constant_extras:
        kind, _, sensor = name.partition(".")
        unit, meaning = CONSTANT_UNITS.get(kind, ("", name))
        row = {"extra": name, "offset": int(layout.idx_extra(name)[0]), "size": dim, "unit": unit, "meaning": meaning}
        if sensor:
            row["sensor"] = sensor
        if kind == "body":
            row["names"] = [f"{k}_m" for k in calib_lengths]
        const.append(row)
    return {
        "order": "time-major: x[k * stride + offset] for instant k, then the accelerometer biases, then the "
                 "constant extras (absolute offsets)",
        "n_inst": layout.n_inst,
        "stride": layout.per_step,
        "per_instant": per,
        "ba": ba,
        "constant_extras": const,
        "params": [{"block": n, "offset": int(params.block(n).ravel()[0]) if params.block(n).size else 0,
                    "n_inst": int(params.block(n).shape[0]), "width": int(params.block(n).shape[1])} for n in params.names()],
    }


def export_solver(cfg, sensors: dict[str, str], chain: str, has_gnss: bool, antenna_segment: str | None,
                  out_dir: str | os.PathLike, window: int | None = None, horizon: int | None = None,
                  opts: CodegenOptions | None = None, force: bool = False) -> dict:
    """Write an exported solver directory (module docstring). Returns the manifest."""
    from gnssmocap import __version__
    from gnssmocap.estimator.problem import Problem, make_spec

    if (window is None) == (horizon is None):
        raise InputError("export-solver needs exactly one of --window L (filter) or --horizon N (smoother)")
    if window is not None and window < 1:
        raise InputError(f"--window must be >= 1, got {window}")
    if horizon is not None and horizon < 2:
        raise InputError(f"--horizon must be >= 2 instants, got {horizon}")
    opts = opts or CodegenOptions()
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not force:
        raise InputError("exists and is not empty; use --force to replace it", file=str(out))
    cfg = cfg.replace(solver="filter", window=int(window)) if window is not None else cfg.replace(solver="smoother")
    if window is not None:
        main = Problem(make_spec(sensors, chain, window + 1, cfg, has_gnss, antenna_segment, arrival_prior=True,
                                 robust_irls=True))
        first = Problem(make_spec(sensors, chain, 2, cfg, has_gnss, antenna_segment, robust_irls=True))
        problems = [main, first]
        mode = {"mode": "filter", "window": int(window)}
    else:
        # the stance-height prior's pairs depend on the data: one placeholder pair per foot
        # (instants 1 and 0) carries its code into the library; a session's own pairs use it
        feet = [s_ for s_, seg in sensors.items() if seg.startswith("foot")]
        main = Problem(make_spec(sensors, chain, horizon, cfg, has_gnss, antenna_segment,
                                 height_pairs=tuple((f, 1, 0) for f in feet)))
        problems = [main]
        mode = {"mode": "smoother", "horizon": int(horizon)}
    entries = _stage_entries(problems)
    code_index = {e[0].name: i for i, e in enumerate(entries)}
    comp = opts.resolved_compiler()
    struct_h = hashlib.sha256()
    struct_h.update(main.spec.key().encode())
    for e in entries:
        struct_h.update(f"{e[0].name}:{e[3]}".encode())
    struct_h.update(f"casadi {ca.__version__} {' '.join(opts.flags)}".encode())

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        funs = [_renamed(f, f"gm_{f.name()}") for _, _, fs, _ in entries for f in fs]
        generate_c(funs, tmp, "gnssmocap_stages", with_header=True)
        dh, dc = _dispatch_sources(entries)
        (tmp / "gnssmocap_dispatch.h").write_text(dh)
        (tmp / "gnssmocap_dispatch.c").write_text(dc)
        for name in ("gnssmocap_nlp.c", "gnssmocap_nlp.h", "example.c"):
            shutil.copyfile(_C_DIR / name, tmp / name)
        write_problem_bin(main.nlp, tmp / "problem.bin", code_index)
        flags = " ".join(f for f in opts.flags if f != "-shared")
        (tmp / "Makefile").write_text(_MAKEFILE.format(cc=comp, cflags=flags))
        (tmp / "build.sh").write_text(_BUILD_SH.format(cc=comp, cflags=flags))
        os.chmod(tmp / "build.sh", 0o755)
        srcs = [tmp / "gnssmocap_stages.c", tmp / "gnssmocap_dispatch.c", tmp / "gnssmocap_nlp.c"]
        t_lib = compile_c(srcs, tmp / LIBRARY, opts)
        t_ex = compile_c([tmp / "example.c"], tmp / "example",
                         CodegenOptions(compiler=opts.compiler, flags=tuple(f for f in opts.flags if f not in ("-shared", "-fPIC"))),
                         extra=("-L" + str(tmp), "-lgnssmocap_solver", "-Wl,-rpath,$ORIGIN"))
        stages_m = []
        nlp = main.nlp
        in_bin = {x.stage.name for x in nlp.derivs}
        for stage, d, fs, h in entries:
            row = {"name": stage.name, "term": stage.term, "kind": stage.kind, "n_z": int(stage.var_idx.shape[1]),
                   "n_theta": int(stage.par_idx.shape[1]), "n_out": int(stage.n_out),
                   "functions": [f"gm_{f.name()}" for f in fs], "hash": h,
                   "in_problem_bin": stage.name in in_bin}
            if stage.kind == "constraint":
                row["lbg"] = [float(v) for v in stage.lbg]
                row["ubg"] = [float(v) for v in stage.ubg]
            stages_m.append(row)
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            **mode,
            "structure_hash": struct_h.hexdigest(),
            "versions": {"gnssmocap": __version__, "casadi": ca.__version__, "compiler": f"{comp} ({compiler_version(comp)})"},
            "flags": list(opts.flags),
            "build_s": {"library": round(t_lib, 3), "example": round(t_ex, 3)},
            "config": cfg.to_dict(),
            "structure": {"sensors": dict(sensors), "chain": chain, "has_gnss": bool(has_gnss), "antenna_segment": antenna_segment,
                          "spec": json.loads(main.spec.key())},
            "problem_bin": {"n_inst": main.spec.n_inst, "arrival_prior": main.spec.arrival_prior},
            "n_x": int(nlp.n_x), "n_p": int(nlp.n_p), "n_g": int(nlp.n_g),
            "variables": _layout_manifest(main.layout, main.params, main.spec.calib_lengths),
            "constraint_rows": {k: list(v) for k, v in nlp.g_ranges.items()},
            "stages": stages_m,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        (tmp / "README.md").write_text(_README.format(**mode_text(manifest), lib=LIBRARY, hash=manifest["structure_hash"][:16]))
        os.chmod(tmp, 0o755)
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def mode_text(m: dict) -> dict:
    if m["mode"] == "filter":
        what = (f"the iterated filter's window of L = {m['window']} steps ({m['window'] + 1} instants, with the "
                "arrival prior; the first window [0, 1] uses the initial priors instead, whose stages are in the "
                "library too)")
    else:
        what = f"the smoother over a horizon of N = {m['horizon']} instants"
    return {"what": what, "n_x": m["n_x"], "n_p": m["n_p"], "n_g": m["n_g"]}


@dataclass
class ExportedSolver:
    """An exported solver directory, opened for ``gnssmocap estimate --solver-dir``."""

    directory: Path
    manifest: dict
    config: object

    @classmethod
    def open(cls, directory: str | os.PathLike) -> "ExportedSolver":
        from gnssmocap.estimator.config import EstimatorConfig

        d = Path(directory)
        mpath = d / "manifest.json"
        if not mpath.is_file():
            raise InputError("not an exported solver (no manifest.json)", file=str(d))
        try:
            m = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"manifest.json is not valid JSON: {err}", file=str(mpath)) from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise InputError(f"not a {FORMAT} manifest", file=str(mpath), field="format")
        if m.get("format_version") != FORMAT_VERSION:
            raise InputError(f"format_version {m.get('format_version')!r}; this gnssmocap reads {FORMAT_VERSION}",
                             file=str(mpath), field="format_version")
        for key in ("config", "stages", "mode"):
            if key not in m:
                raise InputError("missing field", file=str(mpath), field=key)
        if not (d / LIBRARY).is_file():
            raise InputError(f"the library {LIBRARY} is missing; run 'make' in the directory", file=str(d))
        cfg = EstimatorConfig.from_dict(m["config"], source=str(mpath))
        if m["mode"] == "filter":
            cfg = cfg.replace(solver="filter", window=int(m["window"]))
        else:
            cfg = cfg.replace(solver="smoother")
        return cls(d, m, cfg)

    def functions(self, derivs) -> tuple[dict, dict]:
        """The library's functions for the stages ``derivs`` of an NLP, after checking that its
        structure is the exported one (every stage present with the same code hash), and a
        report (``AssembledNLP(functions=...)``)."""
        by_name = {s["name"]: s for s in self.manifest["stages"]}
        lib = str(self.directory / LIBRARY)
        externals = {}
        for i, d in enumerate(derivs):
            name = d.stage.name
            row = by_name.get(name)
            if row is None:
                raise InputError(f"the exported solver has no stage {name!r}: it was exported for another structure "
                                 f"(terms, sensor set or GNSS); export again for this session", file=str(self.directory))
            if d.stage.kind == "quadratic":
                continue
            funs = _stage_functions(d)
            if stage_hash(funs) != row["hash"]:
                raise InputError(f"stage {name!r} of this problem differs from the exported one (another configuration, "
                                 f"sensor set or gnssmocap version); export again", file=str(self.directory))
            try:
                externals[i] = [ca.external(fn, lib) for fn in row["functions"]]
            except RuntimeError as err:
                raise InputError(f"cannot load {row['functions'][0]} from {LIBRARY}: {str(err).splitlines()[0]}",
                                 file=str(self.directory)) from None
        return externals, {"solver_dir": str(self.directory), "structure_hash": self.manifest.get("structure_hash")}


_MAKEFILE = """# Build the exported gnssmocap solver with plain gcc (no other dependency than libm).
CC = {cc}
CFLAGS = {cflags}
SRC = gnssmocap_stages.c gnssmocap_dispatch.c gnssmocap_nlp.c

all: libgnssmocap_solver.so example

libgnssmocap_solver.so: $(SRC) gnssmocap_stages.h gnssmocap_dispatch.h gnssmocap_nlp.h
\t$(CC) $(CFLAGS) -shared $(SRC) -o $@ -lm

example: example.c libgnssmocap_solver.so gnssmocap_nlp.h
\t$(CC) $(filter-out -fPIC,$(CFLAGS)) example.c -L. -lgnssmocap_solver -Wl,-rpath,'$$ORIGIN' -o $@ -lm

clean:
\trm -f libgnssmocap_solver.so example
.PHONY: all clean
"""

_BUILD_SH = """#!/bin/sh
# Same as 'make', for machines without make.
set -e
cd "$(dirname "$0")"
{cc} {cflags} -shared gnssmocap_stages.c gnssmocap_dispatch.c gnssmocap_nlp.c -o libgnssmocap_solver.so -lm
{cc} {cflags} example.c -L. -lgnssmocap_solver -Wl,-rpath,'$ORIGIN' -o example -lm
"""

_README = """# Exported gnssmocap solver

This directory holds the generated C code of {what}: n_x = {n_x} variables,
n_p = {n_p} parameters, n_g = {n_g} constraints (structure hash {hash}...; `manifest.json` has
the layouts, bounds, units, versions and flags).

Build: `make` (or `./build.sh`) with plain gcc. `{lib}` and `example` were built at export.

## From C

```c
#include "gnssmocap_nlp.h"
gm_nlp *nlp = gm_nlp_load("problem.bin");       /* NULL: gm_last_error() says why */
double f, *grad = malloc(gm_n_x(nlp) * sizeof(double));
gm_gradient(nlp, x, p, &f, grad);                /* f(x, p) and its gradient */
gm_constraints(nlp, x, p, g);                    /* g(x, p); bounds gm_lbg / gm_ubg */
gm_jacobian(nlp, x, p, rows, cols, vals);        /* gm_jacobian_nnz() triplets */
gm_hessian(nlp, x, p, lam_f, lam_g, rows, cols, vals);  /* upper triangle, sum duplicates */
gm_nlp_free(nlp);
```

`./example problem.bin x.bin p.bin` prints f, the gradient and g as JSON (x.bin, p.bin: raw
float64 arrays of n_x and n_p values). These are the functions to hand to any NLP solver
(IPOPT's C interface: eval_f, eval_grad_f, eval_g, eval_jac_g, eval_h). x is laid out
time-major (`manifest.json` "variables"); p's blocks are listed under "variables.params" and
are filled from the preprocessed session by `gnssmocap.estimator.problem.Problem.parameters`.
A smoother exported with the body calibration on (`calibrate.lengths`, `calibrate.mounts`) has
constant unknowns after the accelerometer biases ("variables.constant_extras": the segment
lengths `body`, each sensor's mount rotation `mount.<sensor>` and position `mount_r.<sensor>`
corrections); their priors are the parameter blocks `length_prior`, `mount_prior` and
`mount_position_prior`, and the solution's values are read from x at those offsets.

## From Python

    gnssmocap estimate SESSION --solver-dir THIS_DIR -o result.h5

runs the estimate with this directory's configuration and compiled stage functions (nothing
is generated or compiled; a session whose structure differs — other sensors, terms, GNSS —
is refused with the stage that differs). In Python:

    from gnssmocap import api
    from gnssmocap.estimator.export import ExportedSolver
    sol = ExportedSolver.open("THIS_DIR")
    est = api.estimate(api.load_session("walk.h5"), sol.config, codegen=sol)

The stage functions are independent of the horizon, so the library serves recordings of any
length; `problem.bin` (used by the C assembler) is for the size stated above.
"""
