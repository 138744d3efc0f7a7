"""Train MTUNet in the paper's three stages, export it to ONNX, evaluate it on the held-out tracks.

    # the paper's schedule (section III-A; for a GPU):
    python training/train.py --data DIR --out runs/paper --backbone unet1x --width 1 --preset paper
    # the compact model shipped in models/ (this 2-core CPU, one thread):
    python training/train.py --data DIR --out runs/compact --width 0.125 --preset cpu --epochs 2,2,6

Stages: 1 pose subnet (with encoder Blocks 1-4); 2 pose + detection (Blocks 1-5); 3 everything
(segmentation decoder too). Each stage's epochs, batch size, optimiser and learning rate are flags;
`--preset paper` sets the paper's (SGD bs 20 lr 1e-2 x0.9 every 5 epochs, 100 epochs; SGD bs 4 lr 1e-3,
1e-4 from 60 %, 1e-5 from 80 %, 100 epochs; Adam bs 1 lr 1e-4, 1e-5 from 75 %, 100 epochs), `--preset
cpu` a short schedule with Adam that converges in a few epochs. Seeded (weights, shuffling, flips);
one CPU thread by default; a GPU when present.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import anchors as anchors_mod  # noqa: E402
import export as export_mod  # noqa: E402
import losses  # noqa: E402
import mtunet  # noqa: E402
from dataset import VpdDataset, collate  # noqa: E402

STAGE_HEADS = {1: ("pose",), 2: ("pose", "det"), 3: ("seg", "pose", "det")}
PRESETS = {
    "paper": {"epochs": (100, 100, 100), "bs": (20, 4, 1), "opt": ("sgd", "sgd", "adam"), "lr": (1e-2, 1e-3, 1e-4)},
    "cpu": {"epochs": (2, 2, 6), "bs": (16, 8, 8), "opt": ("adam", "adam", "adam"), "lr": (2e-3, 1e-3, 1e-3)},
}


def lr_factor(stage: int, preset: str, epoch: int, frac: float) -> float:
    """Learning-rate multiplier at `epoch` (0-based) / fraction `frac` of the stage done."""
    if stage == 1:
        return 0.9 ** (epoch // 5) if preset == "paper" else (1.0 if frac < 0.75 else 0.3)
    if stage == 2:
        return 1.0 if frac < 0.6 else (0.1 if frac < 0.8 else 0.01)
    return 1.0 if frac < 0.75 else 0.1


def triple(s: str, cast):
    v = [cast(x) for x in str(s).split(",")]
    if len(v) == 1:
        v = v * 3
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"{s!r}: expected one value or three, comma-separated (stage 1,2,3)")
    return tuple(v)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="folder written by `vpd dataset export`")
    p.add_argument("--out", required=True, help="run folder: checkpoints, log.jsonl, model.onnx, eval.json")
    p.add_argument("--backbone", default="unet1x", choices=["unet2x", "unet1x", "mresunet"])
    p.add_argument("--width", type=float, default=0.125)
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--epochs", help="per stage, e.g. 2,2,6 (one value: all stages)")
    p.add_argument("--bs", help="batch size per stage, e.g. 16,8,8")
    p.add_argument("--lr", help="learning rate per stage")
    p.add_argument("--opt", help="optimiser per stage: sgd or adam")
    p.add_argument("--stages", default="1,2,3", help="which stages to run, e.g. 3 to fine-tune a checkpoint")
    p.add_argument("--init", help="checkpoint to start from (model.pt of an earlier run)")
    p.add_argument("--freeze-bn", action="store_true",
                   help="keep BatchNorms in eval mode (running statistics fixed, affine trained): for a checkpoint "
                        "rebuilt by training/from_onnx.py, whose BatchNorms are the folded identity")
    p.add_argument("--limit-train", type=int, help="first N training frames only")
    p.add_argument("--limit-test", type=int, help="first N test frames only (evaluation)")
    p.add_argument("--cache", action="store_true", help="keep decoded frames in memory (about 200 kB each)")
    p.add_argument("--no-flip", action="store_true", help="no horizontal-flip augmentation")
    p.add_argument("--w-seg", type=float, default=1.0)
    p.add_argument("--w-heading", type=float, default=10.0, help="weight of L_R (its values are small: sigmoid space)")
    p.add_argument("--w-road", type=float, default=1.0)
    p.add_argument("--w-det", type=float, default=1.0)
    p.add_argument("--lambda-noobj", type=float, default=1.0)
    p.add_argument("--pose-grid", type=int, default=0,
                   help="pose subnet pooling: 0 the paper's global average pooling, G a G x G grid that keeps position")
    p.add_argument("--amp", default="auto", choices=["auto", "bf16", "off"],
                   help="bf16 autocast (auto: on a CPU with AVX-512 BF16 / AMX, or a CUDA GPU; 2x faster here)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/resume.pt when it exists (written every --ckpt-minutes)")
    p.add_argument("--ckpt-minutes", type=float, default=5.0, help="minutes between resume checkpoints")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: the second core stays free)")
    p.add_argument("--device", default="auto", help="auto (cuda when present), cpu or cuda")
    p.add_argument("--log-every", type=int, default=20)
    p.add_argument("--max-steps", type=int, help="stop each stage after this many steps (smoke tests)")
    p.add_argument("--max-minutes", type=float,
                   help="time budget of the whole training on a busy machine: each stage ends early at its share of it "
                        "(its learning-rate schedule follows elapsed time too); the summary records the steps done")
    p.add_argument("--stage-share", default="0.1,0.2,0.7",
                   help="shares of --max-minutes per stage (cumulative deadlines: time a stage leaves is the next one's)")
    p.add_argument("--no-calibrate-lane", action="store_true",
                   help="keep lane_logits as trained (default: shift the lane bias so logit 0 is the F1-best threshold on training frames)")
    p.add_argument("--no-eval", action="store_true")
    p.add_argument("--fps-frames", type=int, default=100, help="frames timed for the FPS of Table VI")
    p.add_argument("--onnx", help="also copy the exported model here (e.g. models/mtunet-compact.onnx)")
    a = p.parse_args(argv)
    pre = PRESETS[a.preset]
    a.epochs = triple(a.epochs, int) if a.epochs else pre["epochs"]
    a.bs = triple(a.bs, int) if a.bs else pre["bs"]
    a.lr = triple(a.lr, float) if a.lr else pre["lr"]
    a.opt = triple(a.opt, str) if a.opt else pre["opt"]
    a.stages = [int(s) for s in a.stages.split(",")]
    return a


class Logger:
    def __init__(self, path: str):
        self.f = open(path, "a")

    def __call__(self, **rec):
        rec["time"] = round(time.time(), 3)
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items() if k != "time"),
              flush=True)


def train_mode(net, freeze_bn: bool) -> None:
    net.train()
    if freeze_bn:
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()


def save_checkpoint(net, path: str, summary: dict) -> None:
    torch.save({"config": net.cfg.to_dict(), "state_dict": net.state_dict(), "summary": summary}, path + ".tmp")
    os.replace(path + ".tmp", path)


class Clock:
    """Training time that survives a resume: seconds of earlier sittings plus this one's."""

    def __init__(self, before: float = 0.0):
        self.before, self.t0 = before, time.time()

    def __call__(self) -> float:
        return self.before + time.time() - self.t0


def autocast(a, dev):
    if a.amp == "off" or (a.amp == "auto" and not amp_supported(dev)):
        return contextlib.nullcontext()
    return torch.autocast(dev.type, dtype=torch.bfloat16)


def amp_supported(dev) -> bool:
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def run_stage(stage: int, net, ds, a, dev, log, rng, clock, deadline: float | None = None,
              resume: dict | None = None, save_resume=None) -> dict:
    """One stage; `deadline` is on `clock`. `resume` is the stage's state from resume.pt."""
    heads = STAGE_HEADS[stage]
    idx = stage - 1
    epochs, bs, lr0, opt_name = a.epochs[idx], a.bs[idx], a.lr[idx], a.opt[idx]
    params = [p for m in net.stage_modules(heads) for p in m.parameters()]
    if opt_name == "sgd":
        opt = torch.optim.SGD(params, lr=lr0, momentum=0.9)
    elif opt_name == "adam":
        opt = torch.optim.Adam(params, lr=lr0, betas=(0.9, 0.999))
    else:
        raise SystemExit(f"--opt {opt_name!r}: expected sgd or adam")
    # Only the stage's modules learn; BN statistics of the others stay as they are.
    for p in net.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    steps_per_epoch = max(1, len(ds) // bs)
    total = epochs * steps_per_epoch
    if a.max_steps:
        total = min(total, a.max_steps)
    step, seen, epoch0, k0, order = 0, 0, 0, 0, None
    stage_t0 = clock()
    if resume:
        opt.load_state_dict(resume["opt_state"])
        step, seen, epoch0, k0 = resume["step"], resume["seen"], resume["epoch"], resume["k"]
        order = np.asarray(resume["order"])
        rng.bit_generator.state = resume["rng_state"]
        stage_t0 = clock() - resume["stage_elapsed"]
        log(event="resume", stage=stage, step=step, epoch=epoch0 + 1)
    last_ckpt = time.time()
    last = {}
    stopped_early = False
    train_mode(net, a.freeze_bn)
    for epoch in range(epoch0, epochs):
        if order is None or epoch != epoch0:
            order, k0 = rng.permutation(len(ds)), 0
        for k in range(k0, steps_per_epoch):
            if step >= total:
                break
            if deadline is not None and clock() > deadline:
                stopped_early = True
                log(event="time_budget", stage=stage, step=step, steps=total)
                break
            frac = step / max(total, 1)
            if deadline is not None:
                # Under a time budget the schedule follows whichever runs out first, steps or time,
                # so the learning-rate drops still happen when the budget cuts the stage short.
                frac = max(frac, (clock() - stage_t0) / max(deadline - stage_t0, 1e-9))
            for g in opt.param_groups:
                g["lr"] = lr0 * lr_factor(stage, a.preset, epoch, frac)
            flips = rng.random(bs) < (0.0 if a.no_flip else 0.5)
            batch = [ds.get(int(i), bool(f)) for i, f in zip(order[k * bs:(k + 1) * bs], flips)]
            img, mask, heading, road, boxes = collate(batch)
            img, mask, heading, road = img.to(dev), mask.to(dev), heading.to(dev), road.to(dev)
            with autocast(a, dev):
                out = net(img, heads)
            out = {key: v.float() for key, v in out.items()}
            loss = 0.0
            parts = {}
            if "pose" in heads:
                l_r, l_c = losses.pose_loss(out["heading_logit"], out["road_logits"], heading, road, net.cfg.heading_scale_rad)
                loss = loss + a.w_heading * l_r + a.w_road * l_c
                parts.update(l_r=float(l_r), l_c=float(l_c))
            if "det" in heads:
                l_d, dparts = losses.detection_loss(out["detections"], boxes, net.anchors, a.lambda_noobj)
                loss = loss + a.w_det * l_d
                parts.update(dparts)
            if "seg" in heads:
                l_s = losses.lane_loss(out["lane_logits"], mask)
                loss = loss + a.w_seg * l_s
                parts.update(l_s=float(l_s))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            seen += len(batch)
            if not math.isfinite(float(loss)):
                raise SystemExit(f"stage {stage} step {step}: loss is {float(loss)}; lower --lr")
            if step % a.log_every == 0 or step == total:
                el = clock() - stage_t0
                last = dict(stage=stage, epoch=epoch + 1, step=step, steps=total, loss=float(loss),
                            lr=opt.param_groups[0]["lr"], img_per_s=seen / max(el, 1e-9), elapsed_s=round(el, 1),
                            train_s=round(clock(), 1), **parts)
                log(**last)
            if save_resume is not None and time.time() - last_ckpt > 60 * a.ckpt_minutes:
                save_resume(stage, dict(opt_state=opt.state_dict(), step=step, seen=seen, epoch=epoch, k=k + 1,
                                        order=order.tolist(), rng_state=rng.bit_generator.state,
                                        stage_elapsed=clock() - stage_t0))
                last_ckpt = time.time()
        if stopped_early:
            break
        save_checkpoint(net, os.path.join(a.out, "last.pt"), {"stage": stage, "epoch": epoch + 1, "step": step})
        train_mode(net, a.freeze_bn)
    return {"stage": stage, "epochs": epochs, "batch": bs, "lr": lr0, "optimizer": opt_name, "steps": step,
            "planned_steps": total, "images": seen, "seconds": round(clock() - stage_t0, 1)}


@torch.no_grad()
def calibrate_lane(net, ds, dev, n: int = 200, bs: int = 8) -> float:
    """The probability threshold with the best pixel F1 on up to n training frames; folds
    -logit(threshold) into the lane head's bias so that lane_logits > 0 applies it."""
    net.eval()
    thr = np.concatenate([np.linspace(0.05, 0.95, 19), [0.97, 0.98, 0.99]])
    tp = np.zeros_like(thr)
    fp = np.zeros_like(thr)
    fn = np.zeros_like(thr)
    step = max(1, len(ds) // n)
    ids = list(range(0, len(ds), step))[:n]
    for s in range(0, len(ids), bs):
        img, mask, *_ = collate([ds.get(i) for i in ids[s:s + bs]])
        p = torch.sigmoid(net(img.to(dev), ("seg",))["lane_logits"]).cpu().numpy()
        g = mask.numpy() > 0.5
        for k, t in enumerate(thr):
            pr = p > t
            tp[k] += np.sum(pr & g)
            fp[k] += np.sum(pr & ~g)
            fn[k] += np.sum(~pr & g)
    f1 = 2 * tp / np.maximum(2 * tp + fp + fn, 1)
    best = float(thr[int(np.argmax(f1))])
    net.seg_head.bias -= math.log(best / (1 - best))
    return best


def main(argv=None) -> int:
    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    dev = torch.device("cuda" if (a.device == "auto" and torch.cuda.is_available()) else ("cpu" if a.device == "auto" else a.device))
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    rng = np.random.default_rng(a.seed)
    os.makedirs(a.out, exist_ok=True)
    log = Logger(os.path.join(a.out, "log.jsonl"))

    ds = VpdDataset(a.data, "train", cache=a.cache, limit=a.limit_train)
    if len(ds) == 0:
        raise SystemExit(f"{a.data}: no training frames")
    resume_path = os.path.join(a.out, "resume.pt")
    ck = None
    if a.resume and os.path.exists(resume_path):
        ck = torch.load(resume_path, map_location="cpu", weights_only=False)
        net = mtunet.MTUNet(mtunet.MTUNetConfig.from_dict(ck["config"]))
        net.load_state_dict(ck["state_dict"])
    elif a.init:
        net, _ = export_mod.load_checkpoint(a.init)
    else:
        net = mtunet.build(a.backbone, a.width, seed=a.seed, pose_grid=a.pose_grid)
        wh = ds.all_boxes()[:, 2:4]
        try:
            anc = anchors_mod.kmeans_anchors(wh, mtunet.NUM_ANCHORS, seed=a.seed)
            net.set_anchors(anc.tolist())
            log(event="anchors", anchors=[[round(float(v), 2) for v in r] for r in anc], boxes=len(wh),
                mean_best_iou=round(anchors_mod.mean_best_iou(wh, anc), 3))
        except ValueError as e:
            log(event="anchors", note=f"default anchors kept: {e}")
    net.to(dev)
    clock = Clock(ck["clock"] if ck else 0.0)
    stages = list(ck["stages"]) if ck else []
    pos0 = ck["stage_pos"] if ck else 0
    if ck and ck.get("stage_state") is None:
        rng.bit_generator.state = ck["rng_state"]
    amp = not isinstance(autocast(a, dev), contextlib.nullcontext)
    log(event="resume_start" if ck else "start", device=str(dev), threads=a.threads, train_frames=len(ds),
        tracks=",".join(ds.tracks), params=mtunet.count_params(net), backbone=net.cfg.backbone, width=net.cfg.width,
        pose_grid=net.cfg.pose_grid, amp="bf16" if amp else "off", torch=torch.__version__,
        cpu=platform.processor() or platform.machine(), train_s=round(clock(), 1))

    def save_resume(pos: int, stage_state: dict | None) -> None:
        torch.save({"config": net.cfg.to_dict(), "state_dict": net.state_dict(), "stage_pos": pos,
                    "stage_state": stage_state, "stages": stages, "clock": clock(),
                    "rng_state": rng.bit_generator.state}, resume_path + ".tmp")
        os.replace(resume_path + ".tmp", resume_path)

    if a.max_minutes:
        share = dict(zip((1, 2, 3), triple(a.stage_share, float)))
        total_share = sum(share[s] for s in a.stages)
    for pos, s in enumerate(a.stages):
        if pos < pos0:
            continue
        deadline = None
        if a.max_minutes:
            cum = sum(share[x] for x in a.stages[:pos + 1]) / total_share
            deadline = 60 * a.max_minutes * cum
        state = ck["stage_state"] if (ck and pos == pos0) else None
        stages.append(run_stage(s, net, ds, a, dev, log, rng, clock, deadline, state,
                                lambda _stage, st, pos=pos: save_resume(pos, st)))
        save_resume(pos + 1, None)
    t_train = clock()
    lane_thr = None
    if not a.no_calibrate_lane and 3 in a.stages:
        lane_thr = calibrate_lane(net, ds, dev)
        log(event="lane_calibration", threshold=lane_thr)
    net.cpu().eval()
    summary = {
        "data": os.path.abspath(a.data), "train_frames": len(ds), "train_tracks": ds.tracks,
        "backbone": net.cfg.backbone, "width": net.cfg.width, "seed": a.seed, "preset": a.preset,
        "stages": stages, "train_seconds": round(t_train, 1), "lane_threshold": lane_thr,
        "pose_grid": net.cfg.pose_grid, "amp": "bf16" if amp else "off",
        "device": str(dev), "threads": a.threads, "torch": torch.__version__,
        "command": " ".join(["python", "training/train.py"] + (argv if argv is not None else sys.argv[1:])),
    }
    save_checkpoint(net, os.path.join(a.out, "model.pt"), summary)
    onnx_path = os.path.join(a.out, "model.onnx")
    brief = {k: summary[k] for k in ("train_frames", "train_tracks", "backbone", "width", "seed", "preset",
                                     "train_seconds", "lane_threshold", "device", "torch", "pose_grid", "amp")}
    brief["schedule"] = [{k: s[k] for k in ("stage", "epochs", "batch", "lr", "optimizer", "steps", "planned_steps")} for s in stages]
    report = export_mod.export(net, onnx_path, {"vpd.trained": "true", "vpd.training": json.dumps(brief)})
    log(event="export", path=onnx_path, max_abs_diff=max(report.values()), sha256=export_mod.sha256(onnx_path))
    if a.onnx:
        import shutil

        tmp = a.onnx + ".tmp"
        shutil.copyfile(onnx_path, tmp)
        os.replace(tmp, a.onnx)
    if not a.no_eval:
        import evaluate

        r = evaluate.evaluate(onnx_path, a.data, "test", limit=a.limit_test, fps_frames=a.fps_frames)
        r["training"] = summary
        with open(os.path.join(a.out, "eval.json"), "w") as f:
            json.dump(r, f, indent=1)
        print(evaluate.format_tables(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
