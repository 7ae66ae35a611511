"""``gnmap`` commands: the models allowed to run, their approval, calibration and re-export; training."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from cli.common import (
    db_arg,
    flow_server,
    read_engine,
    run_flow,
    set_arg,
    write_engine,
)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    _add_models(sub)
    _add_train(sub)


def _add_models(sub: argparse._SubParsersAction) -> None:
    mo = sub.add_parser("models", help="the models allowed to run: pinned in the package, or approved here")
    db_arg(mo)
    mo.set_defaults(func=_cmd_models)
    msub = mo.add_subparsers(dest="models_command")
    ap = msub.add_parser("approve", help="trust this model (ONNX file with its card) to run in this database")
    ap.add_argument("path", type=Path, help="the ONNX model (its card beside it)")
    db_arg(ap, sub=True)
    ap.set_defaults(func=_cmd_models_approve)
    ca = msub.add_parser(
        "calibrate",
        help="fit a model's confidence and publish thresholds (validation cities, Karlsruhe training patches)",
    )
    ca.add_argument("path", type=Path, nargs="?", help="ONNX model with its card (default: the shipped default)")
    ca.add_argument(
        "--method",
        choices=["gnmap", "vote", "gmm"],
        default="gnmap",
        help="calibrate a classic method instead (writes models/shipped/METHOD.confidence.json)",
    )
    ca.add_argument("--quick", action="store_true", help="smaller validation cities (a smoke test, not for shipping)")
    ca.set_defaults(func=_cmd_models_calibrate)
    rx = msub.add_parser(
        "reexport",
        help="export a model again with the current, faster graph from its own weights (parity checked)",
    )
    rx.add_argument("paths", type=Path, nargs="*", help="ONNX models with their cards (default: every shipped one)")
    rx.add_argument("--tolerance", type=float, default=1e-5, help="largest probability change allowed")
    rx.set_defaults(func=_cmd_models_reexport)


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the fusion model (pretraining, finetuning, ONNX export, card)")
    p.add_argument("--preset", default="default", help="tiny | small | default")
    p.add_argument("--out", type=Path, default=Path("models/shipped"), help="where the .onnx and card go")
    p.add_argument("--work-dir", type=Path, default=None, help="checkpoints (resumable); default data/train/<name>")
    p.add_argument("--no-pretraining", action="store_true", help="the paper's 'w/o pretraining' ablation")
    p.add_argument("--seed", type=int, default=0, help="seed of the training data and the weights")
    p.add_argument("--name", default=None, help="model file stem (default gnmap-<preset>[-nopretrain])")
    p.add_argument("--procedural-only", action="store_true", help="do not use the Karlsruhe training patches")
    set_arg(
        p,
        "FIELD=VALUE",
        "override a GNMapConfig field of the preset (VALUE as JSON, else a string), e.g. finetune_steps=300",
    )
    p.add_argument("--no-prefect", action="store_true", help="run the recipe directly, without a Prefect flow")
    p.set_defaults(func=_cmd_train)


def _cmd_models(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.models import model_listing

    print("| sha256 | name | trusted |\n|---|---|---|")
    for m in model_listing(session_factory(read_engine(args))):
        if m.pinned:
            trusted = "pinned in the package"
        else:
            trusted = f"approved {m.approved_at:%Y-%m-%d %H:%M:%S}" if m.approved_at else "not approved"
        print(f"| {m.sha256} | {m.name} | {trusted} |")
    return 0


def _cmd_models_approve(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.models import approve_model

    card = approve_model(session_factory(write_engine(args)), args.path)  # the card must match the file
    print(f"approved {args.path} (sha256 {card.sha256}): `--model {args.path}` may run it")
    return 0


def _cmd_models_calibrate(args: argparse.Namespace) -> int:
    from bench.calibrate import calibration_scenarios, fit_confidence
    from bench.suite import real_calibration_scenarios, validation_scenarios
    from pipeline.fusion.confidence import classic_confidence_path, confidence_path
    from pipeline.fusion.neural import OnnxFusion, default_model_path
    from pipeline.fusion.registry import classic_calibration_key, classic_method

    command = "gnmap models calibrate" + (f" {args.path}" if args.path else "") + (" --quick" if args.quick else "")
    scenarios = calibration_scenarios(
        validation_scenarios(args.quick) + ([] if args.quick else real_calibration_scenarios())
    )
    if args.method != "gnmap":
        if args.path is not None:
            raise ValueError("a model path goes with --method gnmap only")
        classic = classic_method(args.method, calibrated=False)
        command += f" --method {args.method}"
        model = fit_confidence(classic, classic_calibration_key(args.method), scenarios, command=command)
        out = classic_confidence_path(args.method)
    else:
        path = args.path or default_model_path()
        if path is None:
            raise FileNotFoundError("no model given and none shipped in models/shipped/")
        fusion = OnnxFusion(path, calibrated=False)
        model = fit_confidence(fusion, fusion.calibration_key, scenarios, command=command)
        out = confidence_path(path)
    out.write_text(model.to_json() + "\n")
    fitted = model.fitted_on
    print(f"wrote {out}: ECE on the validation elements {fitted['ece_raw']:.3f} raw -> {fitted['ece_fitted']:.3f}")
    return 0


def _cmd_models_reexport(args: argparse.Namespace) -> int:
    from models.reexport import replace_with_reexport
    from pipeline.fusion.neural import shipped_models

    for path in args.paths or list(shipped_models().values()):
        report = replace_with_reexport(path, args.tolerance)
        print(f"{path}: opset {report.opset}, max |dp| {report.parity_max_abs:.1e} against the old file")
    print("pin the new sha256 in pipeline/fusion/registry.py (PINNED_MODEL_SHA256) for shipped models")
    return 0


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["finetune_steps=300", "pretrain_input=patch_embed"]`` -> ``{"finetune_steps": 300, ...}``.

    Values are JSON where they parse (numbers, lists, booleans), else strings; unknown fields are
    refused when the config is built.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key.strip()] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from models.config import model_name

    name = args.name or model_name(args.preset, not args.no_pretraining)
    work_dir = args.work_dir or Path("data/train") / name
    kwargs = dict(
        work_dir=work_dir,
        pretraining=not args.no_pretraining,
        seed=args.seed,
        model_name=name,
        use_real_maps=not args.procedural_only,
        overrides=parse_overrides(args.set),
    )
    if args.no_prefect:
        from models.recipe import train_model

        result = train_model(args.preset, args.out, **kwargs)
    else:
        from flows.train import train_flow

        with flow_server():
            result = run_flow(train_flow, args.preset, args.out, **kwargs)
    print(f"model {result.onnx_path} (card {result.card_path}), ONNX parity {result.parity_max_abs:.1e}")
    return 0
