"""``bevbench robustness``: every model of a sweep under test-time corruptions (see :mod:`bevbench.robustness`)."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    from bevbench.robustness.catalogue import CATALOGUE, SCENES
    from bevbench.robustness.device import ACCELERATORS
    from bevbench.robustness.engine import ENCODER_BATCH

    p = subparsers.add_parser(
        "robustness",
        help="evaluate every model of a sweep under camera failures, calibration errors, image corruptions, scene shifts",
        description="Evaluate every child of a sweep (default: the latest) on one town under a catalogue of test-time "
        "corruptions at three severities and write robustness.md/.tex/.csv/.png/.json into the sweep's report folder "
        "for that town (docs/robustness.md). Corruptions: " + ", ".join(CATALOGUE) + ".",
    )
    p.add_argument("--town", required=True, help="the evaluated town, e.g. Town02 (all its routes in the dataset)")
    p.add_argument("--sweep", default=None, metavar="RUN_ID", help="parent run id of the sweep (default: the latest sweep)")
    p.add_argument("--models", nargs="+", default=None, metavar="NAME",
                   help="only these children of the sweep, by run name (e.g. the study's six of an extended sweep; default: all)")
    p.add_argument("--corruptions", nargs="+", default=None, metavar="NAME", help="corruptions to run (default: all but the scene shifts)")
    p.add_argument("--severities", nargs="+", default=None, metavar="S", help="severities 1..3 (default: 1 2 3)")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="frames evaluated, evenly spaced over the town's routes (default: all)")
    p.add_argument("--camera", default=None, metavar="NAME", help="camera-crash / camera-removed start at this camera (default: each camera in turn)")
    p.add_argument("--scene", action="append", default=[], metavar="NAME[:S]=DIR",
                   help=f"a re-rendered dataset of the town for a scene shift ({', '.join(SCENES)}); repeatable")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: reports/<sweep id>/<town>/)")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset folder (default: the one recorded on the sweep)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw of the corruptions (default 0)")
    p.add_argument("--batch-size", type=int, default=8, help="frames per batch (default 8)")
    p.add_argument("--workers", type=int, default=2, help="loader worker processes applying the image corruptions (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the main process (default 1: on a busy 2-core machine "
                   "2 threads cost 4-7x the CPU time in OpenMP spin-waits; 0 = torch's default)")
    p.add_argument("--no-fold", action="store_true", help="keep the BatchNorms (default: folded into the convolutions, "
                   "the same logits to 1e-4 and 1.35x less CPU time at the quick preset)")
    p.add_argument("--accelerator", default="auto", choices=list(ACCELERATORS),
                   help="where the model forwards run: cpu, gpu (CUDA) or auto (default: gpu when torch sees CUDA, else cpu); "
                   "the loader workers decode and corrupt the images on the CPU either way")
    p.add_argument("--precision", default="32-true", choices=["32-true", "bf16-mixed"],
                   help="32-true (default) or bf16-mixed: bf16 autocast (CPU or CUDA), faster on CPUs with AVX-512 BF16 / AMX, "
                   "about 1.1x on top of folding here, IoUs within 0.005 of fp32 on the smoke sweep (docs/robustness.md, Speed)")
    p.add_argument("--engine", default="torch", choices=["torch", "openvino"],
                   help="what runs the backbones of the networks with a per-image encoder (CVT, lift): torch (default) or "
                   "openvino (CPU only; OpenVINO Runtime, pip install 'bevbench[openvino]'; 1.6x less backbone time in fp32 "
                   "with features equal to 3e-8, 1.8x in bf16; docs/robustness.md, Speed)")
    p.add_argument("--encoder-batch", type=int, default=None, metavar="N",
                   help=f"images per call of a per-image encoder, either engine (default {ENCODER_BATCH} on the CPU, the whole "
                   "batch on a GPU; 0 = all images of a batch at once): the same features, 1.3-1.4x less backbone time than "
                   "32 images per call at the quick preset on the CPU")
    p.add_argument("--devices", type=int, default=1, metavar="N",
                   help="split each pass's batches over N processes, each holding every model (Lightning Fabric ddp_spawn; "
                   "default 1): N CPU processes, or N GPUs under --accelerator gpu; --workers are shared out")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///./mlflow.db)")
    p.add_argument("--no-log", action="store_true", help="log nothing to MLflow (no metrics on the children, no files on the parent)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bevbench.robustness.catalogue import make_selection
    from bevbench.robustness.runner import run_robustness

    selection = make_selection(args.corruptions, args.severities, args.camera, args.scene)
    result = run_robustness(
        args.town,
        sweep_id=args.sweep,
        selection=selection,
        frames=args.frames,
        out=args.out,
        data_dir=args.data,
        tracking_uri=args.tracking_uri,
        seed=args.seed,
        batch_size=args.batch_size,
        workers=args.workers,
        threads=args.threads,
        log_to_mlflow=not args.no_log,
        progress=True,
        fold=not args.no_fold,
        precision=args.precision,
        devices=args.devices,
        engine=args.engine,
        encoder_batch=args.encoder_batch,
        accelerator=args.accelerator,
        models=args.models,
    )
    for model, s in result.summary.items():
        print(f"{model:>16}: clean mIoU {s['clean_mean_iou']:.3f}  mRR {s['mrr']:.3f}  worst {s['worst'] or '-'} ({s['worst_rr']:.2f})")
    for note in result.notes:
        print(f"note: {note}")
    rt = result.runtime
    print(f"wrote {len(result.files)} files to {result.out_dir} ({result.frames} frames on {rt.get('device_name', 'cpu')}, "
          f"{rt['wall_s']:.0f} s wall, {rt['cpu_s']:.0f} s CPU)")
    return 0
