#!/usr/bin/env python3
"""Keras 3 reference for `trainer bench`: the same networks (5 -> units x layers ReLU -> 2 tanh,
Glorot-uniform weights, zero biases), squared error, Adam, minibatch 512, the same number of
synthetic samples in one timed epoch after a warm-up that compiles the step.

Set up once (outside the repository, nothing is committed):
    python3 -m venv /tmp/keras-venv
    /tmp/keras-venv/bin/pip install "keras>=3.16,<4" "jax[cpu]"
Run with the same cores as the Rust bench, e.g.
    taskset -c 0,1 /tmp/keras-venv/bin/python trainer/bench/keras_reference.py
    taskset -c 0,1 target/release/trainer bench
"""

import argparse
import os
import time

os.environ.setdefault("KERAS_BACKEND", "jax")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

WARMUP_BATCHES = 20


def throughput(keras, np, units, layers, samples, batch_size):
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.0, 1.0, (samples, 5)).astype(np.float32)
    y = (0.9 * rng.uniform(-1.0, 1.0, (samples, 2))).astype(np.float32)
    model = keras.Sequential(
        [keras.Input((5,))]
        + [keras.layers.Dense(units, activation="relu") for _ in range(layers)]
        + [keras.layers.Dense(2, activation="tanh")]
    )
    model.compile(optimizer=keras.optimizers.Adam(1e-4), loss="mse")
    warm = min(samples, WARMUP_BATCHES * batch_size)
    model.fit(x[:warm], y[:warm], batch_size=batch_size, epochs=1, verbose=0, shuffle=False)
    started = time.perf_counter()
    model.fit(x, y, batch_size=batch_size, epochs=1, verbose=0, shuffle=False)
    seconds = time.perf_counter() - started
    return samples / seconds, seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small-samples", type=int, default=1 << 20)
    parser.add_argument("--large-samples", type=int, default=100 * 512)
    parser.add_argument("--batch-size", type=int, default=512)
    args = parser.parse_args()

    import jax
    import keras
    import numpy as np

    print(
        f"keras {keras.__version__}, jax {jax.__version__} ({jax.default_backend()}), "
        f"batch {args.batch_size}, {len(os.sched_getaffinity(0))} CPU threads available"
    )
    for units, layers, samples in [(100, 3, args.small_samples), (1000, 10, args.large_samples)]:
        rate, seconds = throughput(keras, np, units, layers, samples, args.batch_size)
        print(f"{units}-{layers}: {rate:.0f} samples/s ({samples} samples in {seconds:.2f} s)")


if __name__ == "__main__":
    main()
