"""OpenCV peer of `gatelight bench filter`: the pencil filter as OpenCV users write it.

argv: small.png medium.png large.png iterations threads
Prints one JSON object with p50 microseconds per frame for each size (the medium and
large frames resized to 160x120 first).
"""
import json
import sys
import time

import cv2
import numpy as np


def pencil(bgr, kernel, size=None):
    if size is not None:
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_LINEAR)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    dil = cv2.dilate(gray, kernel)
    return cv2.divide(gray, dil, scale=255)


def p50_us(fn, iterations):
    for _ in range(min(50, iterations)):
        fn()
    times = []
    for _ in range(iterations):
        t = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t)
    times.sort()
    return times[len(times) // 2] / 1000.0


def main():
    small_path, medium_path, large_path, iterations, threads = sys.argv[1:6]
    iterations = int(iterations)
    cv2.setNumThreads(int(threads))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    small = cv2.imread(small_path, cv2.IMREAD_COLOR)
    medium = cv2.imread(medium_path, cv2.IMREAD_COLOR)
    large = cv2.imread(large_path, cv2.IMREAD_COLOR)
    out = {
        "opencv_version": cv2.__version__,
        "threads": cv2.getNumThreads(),
        "small_p50_us": p50_us(lambda: pencil(small, kernel), iterations),
        "medium_p50_us": p50_us(lambda: pencil(medium, kernel, (160, 120)), iterations),
        "large_p50_us": p50_us(lambda: pencil(large, kernel, (160, 120)), iterations),
    }
    print(json.dumps(out))


main()
