"""Per-layer PyTorch timings for `dce bench` / `cargo bench --bench kernels` (CPU).

Reads a JSON object {"batch": N, "runs": R, "layers": [...]} on stdin, where each layer is what
`dce::kernels::bench::LayerSpec` serialises to, and prints one JSON object per layer:
{"name", "forward_ms", "backward_ms"} (medians; backward = the backward of y from a fixed random
upstream gradient, as dce times it, through a graph built once, with the input gradient only
where the layer needs one, as in training).
"""
import json
import sys
import time

import torch
import torch.nn.functional as F


def median_ms(fn, runs):
    fn()
    ts = []
    for _ in range(max(runs, 3)):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    n = len(ts)
    return ts[n // 2] if n % 2 else 0.5 * (ts[n // 2 - 1] + ts[n // 2])


def main():
    cfg = json.load(sys.stdin)
    batch, runs = cfg["batch"], cfg["runs"]
    torch.manual_seed(0)
    for l in cfg["layers"]:
        h, w = l["input"]
        ci, co = l["in_channels"], l["out_channels"]
        kh, kw = l["kernel"]
        x = torch.randn(batch, ci, h, w, requires_grad=l["input_grad"])
        if l["transposed"]:
            wt = (torch.randn(ci, co, kh, kw) * 0.05).requires_grad_()
            fn = lambda x: F.conv_transpose2d(x, wt, b, stride=l["stride"], padding=l["padding"], output_padding=l["output_padding"])
        else:
            wt = (torch.randn(co, ci, kh, kw) * 0.05).requires_grad_()
            fn = lambda x: F.conv2d(x, wt, b, stride=l["stride"], padding=l["padding"])
        b = torch.zeros(co, requires_grad=True)
        with torch.no_grad():
            fwd = median_ms(lambda: fn(x), runs)

        # The backward alone, through a graph built once (as dce times it): a difference of two
        # noisy timings (forward+backward minus forward) came out at zero under load.
        y = fn(x)
        upstream = torch.randn_like(y)

        def backward():
            for t in (x, wt, b):
                t.grad = None
            y.backward(upstream, retain_graph=True)

        bwd = median_ms(backward, runs)
        print(json.dumps({"name": l["name"], "forward_ms": fwd, "backward_ms": bwd}), flush=True)


if __name__ == "__main__":
    main()
