"""Peers of `gatelight bench model`: the same PencilNet, with the same weights, in
Keras/TensorFlow-CPU (the authors' framework) and in ONNX Runtime's CPU provider.

argv: ENGINE WEIGHTS.safetensors INPUT.npy THREADS ITERATIONS
  ENGINE: keras-infer | keras-train | onnx-infer
Prints one JSON object: p50/p99 in ms, peak RSS in MB, the engine's version and, for the
inference engines, the output on INPUT.npy (to check that the peers compute our function).
"""
import json
import os
import resource
import sys
import time

import numpy as np
from safetensors.numpy import load_file

FILTERS = [16, 32, 16, 16, 16, 16]
EPS = 1e-5


def timings(fn, iterations, warmup=20):
    for _ in range(warmup):
        fn()
    t = []
    for _ in range(iterations):
        s = time.perf_counter_ns()
        fn()
        t.append((time.perf_counter_ns() - s) / 1e6)
    t.sort()
    return t[len(t) // 2], t[min(len(t) - 1, int(len(t) * 0.99))]


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def keras_model(w, tf):
    from tensorflow import keras

    l2 = keras.regularizers.l2(2e-4)
    x = inp = keras.Input((120, 160, 3))
    for i, f in enumerate(FILTERS):
        x = keras.layers.Conv2D(f, 3, padding="same", kernel_regularizer=l2, bias_regularizer=l2, name=f"conv{i+1}")(x)
        x = keras.layers.BatchNormalization(momentum=0.997, epsilon=EPS, name=f"bn{i+1}")(x)
        x = keras.layers.ReLU()(x)
        if i < 5:
            x = keras.layers.MaxPooling2D(2)(x)
    x = keras.layers.Flatten()(x)
    x = keras.layers.Dense(60, kernel_regularizer=l2, bias_regularizer=l2, name="dense")(x)
    out = keras.layers.Reshape((3, 4, 5))(x)
    model = keras.Model(inp, out)
    for i in range(6):
        b = f"block{i+1}"
        model.get_layer(f"conv{i+1}").set_weights([w[f"{b}.conv.weight"].transpose(2, 3, 1, 0), w[f"{b}.conv.bias"]])
        model.get_layer(f"bn{i+1}").set_weights(
            [w[f"{b}.bn.weight"], w[f"{b}.bn.bias"], w[f"{b}.bn.running_mean"], w[f"{b}.bn.running_var"]]
        )
    model.get_layer("dense").set_weights([w["dense.weight"].T, w["dense.bias"]])
    return model


def gate_loss(tf, y, p):
    obj = y[..., 0]
    xy = tf.square(y[..., 1] - p[..., 1]) + tf.square(y[..., 2] - p[..., 2])
    conf = tf.square(y[..., 0] - p[..., 0])
    cell = obj * (5 * xy + 5 * conf + 5 * tf.square(y[..., 3] - p[..., 3]) + 5 * tf.square(y[..., 4] - p[..., 4]))
    cell += (1 - obj) * 0.5 * conf
    return tf.reduce_mean(tf.reduce_sum(cell, axis=-1))


def run_keras(mode, w, x1, threads, iterations):
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import tensorflow as tf

    tf.config.threading.set_intra_op_parallelism_threads(threads)
    tf.config.threading.set_inter_op_parallelism_threads(1)
    model = keras_model(w, tf)
    out = {"engine": "keras", "version": tf.__version__, "threads": threads}
    if mode == "infer":
        x = tf.constant(np.repeat(x1[:, :, :, None], 3, axis=3))

        @tf.function
        def infer(x):
            return model(x, training=False)

        out["output"] = infer(x).numpy().reshape(-1).tolist()
        out["p50_ms"], out["p99_ms"] = timings(lambda: infer(x).numpy(), iterations)
    else:
        rng = np.random.default_rng(0)
        xb = tf.constant(rng.random((32, 120, 160, 3), dtype=np.float32))
        yb = np.zeros((32, 3, 4, 5), np.float32)
        yb[:, 1, 2] = [1.0, 0.4, 0.6, 4.0, 0.1]
        yb = tf.constant(yb)
        opt = tf.keras.optimizers.Adam(1e-3)

        @tf.function
        def step(x, y):
            with tf.GradientTape() as tape:
                p = model(x, training=True)
                loss = gate_loss(tf, y, p) + tf.add_n(model.losses)
            grads = tape.gradient(loss, model.trainable_variables)
            opt.apply_gradients(zip(grads, model.trainable_variables))
            return loss

        out["p50_ms"], out["p99_ms"] = timings(lambda: step(xb, yb).numpy(), iterations, warmup=3)
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def run_onnx(w, x1, threads, iterations):
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(arr.astype(np.float32), name))
        return name

    cur = "x"
    for i, f in enumerate(FILTERS):
        b = f"block{i+1}"
        k = w[f"{b}.conv.weight"]
        if i == 0:
            k = k.sum(axis=1, keepdims=True)  # one input channel, as ours
        # Batch norm folded into the convolution, as an inference engine is given it.
        scale = w[f"{b}.bn.weight"] / np.sqrt(w[f"{b}.bn.running_var"] + EPS)
        kf = k * scale[:, None, None, None]
        bf = (w[f"{b}.conv.bias"] - w[f"{b}.bn.running_mean"]) * scale + w[f"{b}.bn.bias"]
        nodes.append(helper.make_node("Conv", [cur, const(f"{b}.k", kf), const(f"{b}.b", bf)], [f"{b}.c"], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"{b}.c"], [f"{b}.r"]))
        cur = f"{b}.r"
        if i < 5:
            nodes.append(helper.make_node("MaxPool", [cur], [f"{b}.p"], kernel_shape=[2, 2], strides=[2, 2]))
            cur = f"{b}.p"
    nodes.append(helper.make_node("Transpose", [cur], ["hwc"], perm=[0, 2, 3, 1]))
    nodes.append(helper.make_node("Reshape", ["hwc", const("flat_shape", np.array([1, 240]).astype(np.int64))], ["flat"]))
    inits[-1] = numpy_helper.from_array(np.array([1, 240], dtype=np.int64), "flat_shape")
    nodes.append(helper.make_node("Gemm", ["flat", const("dense.w", w["dense.weight"]), const("dense.b", w["dense.bias"])], ["y"], transB=1))
    graph = helper.make_graph(
        nodes,
        "pencilnet",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 120, 160])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 60])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    x = x1[None, :, :, :].astype(np.float32)
    out = {"engine": "onnxruntime", "version": ort.__version__, "threads": threads}
    out["output"] = sess.run(["y"], {"x": x})[0].reshape(-1).tolist()
    out["p50_ms"], out["p99_ms"] = timings(lambda: sess.run(["y"], {"x": x}), iterations)
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def main():
    engine, weights, input_path, threads, iterations = sys.argv[1:6]
    threads, iterations = int(threads), int(iterations)
    w = load_file(weights)
    x1 = np.load(input_path).astype(np.float32)  # [1, 120, 160]
    if engine == "keras-infer":
        out = run_keras("infer", w, x1, threads, iterations)
    elif engine == "keras-train":
        out = run_keras("train", w, x1, threads, iterations)
    elif engine == "onnx-infer":
        out = run_onnx(w, x1, threads, iterations)
    else:
        raise SystemExit(f"unknown engine {engine}")
    print(json.dumps(out))


main()
