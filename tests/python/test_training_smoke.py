"""Training smoke test: a few steps of each stage on a tiny dataset, ONNX export, onnxruntime check
against PyTorch, evaluation. Skipped, saying so, when PyTorch is not installed."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

SKIP_MSG = "PyTorch not installed: training smoke test SKIPPED (scripts/setup --training makes the training venv; scripts/test runs this file there)"
try:
    import torch
except ImportError:
    import warnings

    warnings.warn(SKIP_MSG)  # shown in pytest's warnings summary even under -q
    pytest.skip(SKIP_MSG, allow_module_level=True)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "training"))

import anchors  # noqa: E402
import dataset  # noqa: E402
import export  # noqa: E402
import losses  # noqa: E402
import mtunet  # noqa: E402

torch.set_num_threads(1)


def test_train_export_evaluate(tmp_path):
    data = dataset.write_fake_dataset(str(tmp_path / "data"), frames_per_track=4)
    run = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "training", "train.py"), "--data", data, "--out", str(run),
           "--width", "0.0625", "--epochs", "1", "--bs", "2", "--max-steps", "2", "--fps-frames", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Table V / VI" in r.stdout and "Heading MAE" in r.stdout
    ev = json.loads((run / "eval.json").read_text())
    assert ev["table_v"]["frames"] == 4 and ev["table_v"]["tracks"] == ["t-test"]
    # The exported file matches the checkpoint (export re-checks at 1e-4), carries the contract.
    net, _ = export.load_checkpoint(str(run / "model.pt"))
    report = export.check_onnx(net, str(run / "model.onnx"), batch=3)
    assert max(report.values()) <= 1e-4
    import onnxruntime as ort

    s = ort.InferenceSession(str(run / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in s.get_inputs()] == ["image"]
    assert s.get_inputs()[0].shape == ["N", 3, 228, 228]
    assert [o.name for o in s.get_outputs()] == ["lane_logits", "heading", "road_type", "detections"]
    meta = s.get_modelmeta().custom_metadata_map
    anc = json.loads(meta["vpd.anchors_px"])
    assert len(anc) == 3 and meta["vpd.road_type_order"] == "left,straight,right"
    assert json.loads(meta["vpd.training"])["train_tracks"] == ["t-train"]


def test_shapes_and_table_vi_counts():
    net = mtunet.build("unet1x", 1.0)
    assert abs(mtunet.count_params(net.backbone) + mtunet.count_params(net.seg_head) - 7.77e6) < 0.05e6  # Table I: 7.77 M
    small = mtunet.build("unet1x", 0.125).eval()
    out = mtunet.ContractModel(small)(torch.rand(2, 3, 228, 228))
    assert [tuple(o.shape) for o in out] == [(2, 1, 228, 228), (2, 1), (2, 3), (2, 18, 15, 15)]
    assert torch.allclose(out[2].sum(1), torch.ones(2))
    for kind in ("unet2x", "mresunet"):
        o = mtunet.build(kind, 0.0625).eval()(torch.rand(1, 3, 228, 228))
        assert o["detections"].shape == (1, 18, 15, 15) and o["lane_logits"].shape == (1, 1, 228, 228)


def test_losses_behave():
    # CIoU is 1 for identical boxes and drops as they separate.
    b = torch.tensor([[50.0, 50.0, 20.0, 10.0]])
    assert torch.allclose(losses.ciou(b, b), torch.ones(1), atol=1e-5)
    assert losses.ciou(b + torch.tensor([[5.0, 0, 0, 0]]), b) < losses.ciou(b + torch.tensor([[1.0, 0, 0, 0]]), b)
    # A detection map that encodes the ground truth scores a lower loss than a blank one.
    anc = torch.tensor([[10.0, 8.0], [20.0, 15.0], [40.0, 30.0]])
    gt = [torch.tensor([[100.0, 80.0, 20.0, 15.0]])]
    good = torch.zeros(1, 18, 15, 15)
    good[:, 4::6] = -8
    cx, cy = 110.0, 87.5
    j, i = int(cx // losses.CELL), int(cy // losses.CELL)
    good[0, 6 + 4, i, j] = 8
    good[0, 6 + 0, i, j] = torch.logit(torch.tensor(cx / losses.CELL - j))
    good[0, 6 + 1, i, j] = torch.logit(torch.tensor(cy / losses.CELL - i))
    blank = torch.zeros(1, 18, 15, 15)
    assert losses.detection_loss(good, gt, anc)[0] < losses.detection_loss(blank, gt, anc)[0]
    # Heading target is the sigmoid of heading / scale; the inverse recovers radians.
    h = torch.tensor([-0.2, 0.0, 0.05])
    assert torch.allclose(mtunet.heading_from_output(mtunet.heading_to_target(h)), h, atol=1e-6)


def test_kmeans_anchors_sorted_and_fit():
    rng = np.random.default_rng(0)
    wh = np.concatenate([rng.normal(m, 1.0, (50, 2)) for m in (10, 30, 60)])
    a = anchors.kmeans_anchors(wh, 3)
    assert np.all(np.diff(a[:, 0] * a[:, 1]) > 0)
    assert np.allclose(a, [[10, 10], [30, 30], [60, 60]], atol=2)
    with pytest.raises(ValueError):
        anchors.kmeans_anchors(wh[:2], 3)


def test_dataset_flip_keeps_labels_consistent(tmp_path):
    root = dataset.write_fake_dataset(str(tmp_path / "d"), frames_per_track=3)
    ds = dataset.VpdDataset(root, "train")
    s, f = ds.get(0), ds.get(0, flip=True)
    assert np.array_equal(f.image, s.image[:, ::-1]) and np.array_equal(f.mask, s.mask[:, ::-1])
    assert f.heading_rad == -s.heading_rad and {s.road_type, f.road_type} == {0, 2}
    assert f.boxes[0, 0] == 228 - s.boxes[0, 0] - s.boxes[0, 2]
    with pytest.raises(dataset.DatasetError, match="manifest.json: not found"):
        dataset.VpdDataset(str(tmp_path), "train")


def test_resume_continues_a_run(tmp_path):
    """A run stopped after its first stage continues from resume.pt: the finished stage is not
    trained again and the run ends with the same export as one that was not stopped."""
    data = dataset.write_fake_dataset(str(tmp_path / "data"), frames_per_track=4)
    run = tmp_path / "run"
    base = [sys.executable, os.path.join(ROOT, "training", "train.py"), "--data", data, "--out", str(run),
            "--width", "0.0625", "--epochs", "1", "--bs", "2", "--max-steps", "2", "--fps-frames", "2",
            "--resume", "--ckpt-minutes", "0", "--pose-grid", "2", "--amp", "off", "--no-eval"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    r = subprocess.run(base + ["--stages", "1"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    ck = torch.load(str(run / "resume.pt"), map_location="cpu", weights_only=False)
    assert ck["stage_pos"] == 1 and ck["stage_state"] is None
    r = subprocess.run(base, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    events = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert any(e.get("event") == "resume_start" for e in events)
    # Stage 1 ran once, in the first sitting; stages 2 and 3 in the second.
    assert sorted({e["stage"] for e in events if "step" in e and "loss" in e}) == [1, 2, 3]
    net, ck = export.load_checkpoint(str(run / "model.pt"))
    assert net.cfg.pose_grid == 2 and [s["stage"] for s in ck["summary"]["stages"]] == [1, 2, 3]


def test_checkpoint_rebuilt_from_onnx(tmp_path):
    # A model whose BatchNorms are far from the identity, exported (the export folds them), comes
    # back from the ONNX file as a checkpoint computing the same outputs; with the lane
    # calibration recorded in the file, the rebuilt lane head is the uncalibrated one.
    import from_onnx

    net = mtunet.build("unet1x", 0.0625, seed=3, pose_grid=4).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    path = str(tmp_path / "m.onnx")
    export.export(net, path, extra_meta={"vpd.training": json.dumps({"lane_threshold": 0.9})})
    rebuilt = from_onnx.rebuild(path)
    assert from_onnx.check(rebuilt, path) < 1e-4
    x = torch.rand(1, 3, 228, 228)
    with torch.no_grad():
        want = net(x)
        got = rebuilt(x)
    for k in want:
        assert torch.allclose(want[k], got[k], atol=1e-4), k
    out = tmp_path / "model.pt"
    assert from_onnx.main(["--onnx", path, "--out", str(out)]) == 0
    ck, _ = export.load_checkpoint(str(out))
    shift = float((ck.seg_head.bias - rebuilt.seg_head.bias).item())
    assert abs(shift - np.log(0.9 / 0.1)) < 1e-5


def test_upconvs_rewritten_as_conv_and_depth_to_space_are_exact():
    """quantize.upconvs_as_conv: a kernel-equals-stride ConvTranspose becomes a 1x1 Conv and a
    DepthToSpace with the same outputs; other ConvTransposes and narrow ones are left alone."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    import quantize

    rng = np.random.default_rng(3)
    w_up = rng.standard_normal((8, 16, 2, 2)).astype(np.float32)
    b_up = rng.standard_normal(16).astype(np.float32)
    w_k3 = rng.standard_normal((16, 4, 3, 3)).astype(np.float32)
    w_narrow = rng.standard_normal((4, 2, 2, 2)).astype(np.float32)
    g = helper.make_graph(
        [helper.make_node("ConvTranspose", ["x", "w_up", "b_up"], ["up"], name="up", kernel_shape=[2, 2], strides=[2, 2]),
         helper.make_node("ConvTranspose", ["up", "w_k3"], ["k3"], name="k3", kernel_shape=[3, 3], strides=[2, 2]),
         helper.make_node("ConvTranspose", ["k3", "w_narrow"], ["y"], name="narrow", kernel_shape=[2, 2], strides=[2, 2])],
        "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 8, 5, 7])],
        [helper.make_tensor_value_info("up", TensorProto.FLOAT, ["N", 16, 10, 14]),
         helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 2, 42, 58])],
        [numpy_helper.from_array(a, n) for a, n in ((w_up, "w_up"), (b_up, "b_up"), (w_k3, "w_k3"), (w_narrow, "w_narrow"))])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    before = m.SerializeToString()
    done = quantize.upconvs_as_conv(m, min_channels=4)
    assert done == ["up"]
    ops = [n.op_type for n in m.graph.node]
    assert ops == ["Conv", "DepthToSpace", "ConvTranspose", "ConvTranspose"], ops
    assert "w_up" not in {t.name for t in m.graph.initializer}
    onnx.checker.check_model(m)
    x = rng.standard_normal((2, 8, 5, 7)).astype(np.float32)
    ref = ort.InferenceSession(before, providers=["CPUExecutionProvider"]).run(None, {"x": x})
    new = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    assert ref[0].shape == new[0].shape == (2, 16, 10, 14)
    for a, b in zip(ref, new):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_export_check_is_relative_to_the_output_size(tmp_path):
    # A trained model's raw detection logits reach hundreds on random inputs; float32 sums of
    # another order then differ by more than 1e-4 absolute. The check scales with the output.
    net = mtunet.build("unet1x", 0.0625, seed=0)
    with torch.no_grad():
        for p in net.det.parameters():
            p.mul_(30.0)
    path = str(tmp_path / "big.onnx")
    report = export.export(net, path, {"vpd.trained": "false"})
    with torch.no_grad():
        x = torch.rand(2, 3, 228, 228, generator=torch.Generator().manual_seed(2))
        big = float(mtunet.ContractModel(net.eval())(x)[3].abs().max())
    assert big > 100 and report["detections"] <= 1e-4 * big
