"""``gnssmocap estimate``: estimate a session with the smoother or the filter."""

from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "estimate",
        help="estimate every segment's trajectory from a session (smoother or filter)",
        description="Solve the MAP problem of eq. 2.21 for a session and write a result file, then "
        "check it against its data (the consistency report, docs/robustness.md). Exit status 0 when "
        "the solver converged and the result passed the check, 1 when the solver did not converge "
        "(the result is written and marked not converged), 3 when it converged but failed the check "
        "(written and marked suspect, with the reason), 2 on bad input (checked before any work), "
        "130 / 143 when stopped by SIGINT (Ctrl-C) / SIGTERM (nothing is written, an existing file "
        "is left as it was; see --keep-partial).",
    )
    p.add_argument("session", help="session file (HDF5, docs/session-format.md)")
    p.add_argument("-o", "--output", required=True, help="result file to write (HDF5, docs/results-format.md)")
    p.add_argument("--solver", choices=("smoother", "filter"), help="whole-recording smoother (default) or moving-window filter")
    p.add_argument("--window", type=int, help="filter window length L in steps (default 10)")
    p.add_argument("--no-gnss", action="store_true", help="leave out the GNSS position and velocity terms")
    p.add_argument("--no-contacts", action="store_true", help="leave out the zero-velocity (foot contact) term")
    p.add_argument(
        "--joints",
        metavar="MODE",
        help="joint constraints c_bio: 'constraint' (hard, default), 'penalty' or 'penalty:SIGMA_M', or 'off'",
    )
    p.add_argument("--codegen", action="store_true",
                   help="evaluate the stage functions from generated C, compiled with gcc once and cached in "
                   "$GNSSMOCAP_CACHE or ~/.cache/gnssmocap (same result, faster)")
    p.add_argument("--solver-dir", metavar="DIR",
                   help="run on a solver exported by 'gnssmocap export-solver' (its configuration and compiled library)")
    p.add_argument("--config", metavar="FILE.toml", help="configuration file (see README: Configuration)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration value, e.g. --set terms.hinge=off --set solver_options.max_iter=50")
    p.add_argument("--max-solve-time", "--max-time", dest="max_time", type=float, metavar="S",
                   help="limit the solver to S seconds of wall time; reading, preprocessing and writing come on top. "
                   "Smoother: IPOPT's own time limit, for each solve (a re-solve after GNSS outlier rejection gets its "
                   "own S). Filter: no new step starts S seconds after the estimate began; the instants so far are "
                   "written. The result is then marked not converged (exit 1). --max-time: the old spelling")
    p.add_argument("--force", action="store_true", help="overwrite an existing result file")
    p.add_argument("--keep-partial", action="store_true",
                   help="when stopped by SIGINT/SIGTERM, write the last iterate to OUTPUT with '.partial' before its "
                   "suffix (e.g. walk.partial.h5), marked not converged with its true cost and constraint violation")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def build_config(args, base=None):
    from gnssmocap.errors import InputError
    from gnssmocap.estimator.config import EstimatorConfig

    if base is not None:
        cfg = base
    else:
        cfg = EstimatorConfig.from_toml(args.config) if args.config else EstimatorConfig()
    sets = list(args.overrides)
    if args.solver:
        sets.append(f"solver={args.solver}")
    if args.window is not None:
        sets.append(f"window={args.window}")
    if args.no_gnss:
        sets += ["terms.gnss_position=false", "terms.gnss_velocity=false"]
    if args.no_contacts:
        sets.append("terms.contacts=false")
    if args.joints:
        mode, _, sigma = args.joints.partition(":")
        if mode not in ("constraint", "penalty", "off") or (sigma and mode != "penalty"):
            raise InputError(f"--joints must be constraint, penalty, penalty:SIGMA_M or off; got {args.joints!r}")
        sets.append(f'terms.joints="{mode}"')
        if sigma:
            try:
                float(sigma)
            except ValueError:
                raise InputError(f"--joints penalty:SIGMA_M needs a number, got {sigma!r}") from None
            sets.append(f"sigmas.joint_m={sigma}")
    if args.max_time is not None:
        if args.max_time <= 0:
            raise InputError(f"--max-solve-time must be positive, got {args.max_time}")
        sets.append(f"solver_options.max_time_s={args.max_time}")
    cfg = cfg.with_overrides(sets) if sets else cfg
    return cfg


def partial_path(output: str) -> str:
    """OUTPUT with ``.partial`` before its suffix: ``walk.h5`` -> ``walk.partial.h5``."""
    from pathlib import Path

    p = Path(output)
    return str(p.with_name(f"{p.stem}.partial{p.suffix or '.h5'}"))


def run(args: argparse.Namespace) -> int:
    from gnssmocap import api
    from gnssmocap.cli.messages import estimate_summary
    from gnssmocap.errors import InputError
    from gnssmocap.estimator import interrupt
    from gnssmocap.estimator.config import validate_solver_options
    from gnssmocap.io.atomic import check_writable_target

    codegen = None
    if args.solver_dir:
        from gnssmocap.estimator.export import ExportedSolver

        if args.codegen or args.config or args.solver or args.window is not None:
            raise InputError("--solver-dir brings its own configuration and code; leave out --codegen, --config, --solver and --window")
        codegen = ExportedSolver.open(args.solver_dir)
        cfg = codegen.config
        if args.overrides or args.no_gnss or args.no_contacts or args.joints or args.max_time is not None:
            cfg = build_config(args, base=cfg)
            changed = sorted(k for k, v in cfg.terms.__dict__.items() if getattr(codegen.config.terms, k) != v)
            changed += sorted(f"calibrate.{k}" for k, v in cfg.calibrate.__dict__.items()
                              if getattr(codegen.config.calibrate, k) != v)
            if changed or cfg.robust.loss != codegen.config.robust.loss:
                what = ", ".join(k if k.startswith("calibrate.") else f"terms.{k}" for k in changed) or "robust.loss"
                raise InputError(f"the exported solver was built without this change of {what}; its compiled stages "
                                 f"cannot run that problem: export again with these settings", file=args.solver_dir)
    else:
        cfg = build_config(args)
        if args.codegen:
            codegen = True
    if args.window is not None and cfg.solver != "filter":
        raise InputError("--window sets the filter's window length and does nothing for the smoother: "
                         "add --solver filter or leave --window out")
    validate_solver_options(cfg.solver_options)
    check_writable_target(args.output, overwrite=args.force)
    if args.keep_partial:
        check_writable_target(partial_path(args.output), overwrite=args.force)
    session = api.load_session(args.session, truth=False)  # the estimate does not use the ground truth
    try:
        with interrupt.signals():
            est = api.estimate(session, cfg, progress=not args.quiet, codegen=codegen)
    except interrupt.Interrupted as stop:
        import signal

        name = signal.Signals(stop.signum).name
        if not args.quiet:
            print(file=sys.stderr)
        if args.keep_partial and stop.partial is not None:
            path = partial_path(args.output)
            api.save_result(stop.partial, path, overwrite=args.force)
            st = stop.partial.stats
            print(f"gnssmocap estimate: stopped by {name}; the last iterate (not converged, cost {st.cost:.4g}, max "
                  f"constraint violation {st.max_violation:.2e}) -> {path}; {args.output} not written", file=sys.stderr)
        else:
            print(f"gnssmocap estimate: stopped by {name}; nothing written ({args.output} left as it was)", file=sys.stderr)
        return stop.exit_code
    api.save_result(est, args.output, overwrite=args.force)
    st = est.stats
    msg = estimate_summary(est, args.output)  # gnssmocap.cli.messages: no "nan" in it
    print(msg, file=sys.stderr if not est.converged else sys.stdout)
    if est.consistency is not None:
        print(est.consistency.summary(), file=sys.stderr if est.suspect else sys.stdout)
    if not est.converged:
        print(f"gnssmocap estimate: the solver did not converge ({st.status}); the result is marked as not converged",
              file=sys.stderr)
        return 1
    if est.suspect:
        print(f"gnssmocap estimate: the result does not fit its data ({est.suspect_reason}); it is marked suspect",
              file=sys.stderr)
        return 3
    return 0
