"""The Python side of `vpd bench perception`'s comparison: the same model through Python onnxruntime,
with the same session options as vpd (intra-op threads, no spinning, all graph optimisations), on the
JPEG frames of a log, decode (PIL) + pre-processing (numpy) + inference, at batch 1 and 8.
No lane post-processing (vpd's is Rust only), so this is an upper bound for a Python pipeline.

    $VPD_VENV/bin/python benches/perception_python.py --log LOG.mcap --model models/mtunet-compact.onnx [--threads 2] [--seconds 3]
"""
import argparse
import io
import json
import time

import numpy as np
import onnxruntime as ort
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image


def frames(path, n):
    out = []
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in r.iter_decoded_messages(topics=["/camera/front"]):
            out.append(bytes(msg.data))
            if len(out) >= n:
                break
    return out


def preprocess(data):
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if img.size != (228, 228):
        img = img.resize((228, 228), Image.BILINEAR)
    return (np.asarray(img, dtype=np.float32) / 255.0).transpose(2, 0, 1)


def measure(sess, jpegs, batch, seconds):
    """Median and best rate over windows of 8 frames (as `vpd bench perception`)."""
    window = max(batch, 8)

    def one(k):
        inf, t0 = 0.0, time.perf_counter()
        for j in range(k, k + window, batch):
            x = np.stack([preprocess(f) for f in jpegs[j : j + batch]])
            t1 = time.perf_counter()
            sess.run(None, {"image": x})
            inf += time.perf_counter() - t1
        return window / (time.perf_counter() - t0), window / inf

    one(0)
    rates, inf_rates, k = [], [], 0
    start = time.perf_counter()
    while len(rates) < 3 or time.perf_counter() - start < seconds:
        r, i = one(k % (len(jpegs) - window + 1))
        rates.append(r)
        inf_rates.append(i)
        k += window
    return {"fps": float(np.median(rates)), "fps_best": max(rates), "inference_fps": float(np.median(inf_rates))}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--log", required=True)
    p.add_argument("--model", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seconds", type=float, default=3.0)
    a = p.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    jpegs = frames(a.log, 64)
    b1 = measure(sess, jpegs, 1, a.seconds)
    b8 = measure(sess, jpegs, 8, a.seconds)
    print(json.dumps({"model": a.model, "threads": a.threads, "fps_b1": b1["fps"], "fps_b8": b8["fps"],
                      "fps_b1_best": b1["fps_best"], "fps_b8_best": b8["fps_best"],
                      "inference_fps_b1": b1["inference_fps"], "inference_fps_b8": b8["inference_fps"]}, indent=2))


if __name__ == "__main__":
    main()
