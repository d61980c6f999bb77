"""The benchmark suite of ResWorld Serve (``resworld bench``, ``make bench``).

One run measures every number of DESIGN section 4 side by side on one machine and
writes them as Markdown (``docs/BENCHMARKS.md``) and JSON. Sections (``bench/suite.py``
lists them in run order):

* ``stages``: onnxruntime vs PyTorch eager per stage and per frame, tiny and official;
* ``stateful``: the service's cached per-frame path vs recomputing all k + 1 frames;
* ``overhead``: HTTP, decode, state and serialisation around the model, real uvicorn;
* ``concurrency``: the load tester at 1..8 sessions, dynamic batching on and off;
* ``roofline``: measured fp32 matmul peak, FLOPs per stage from the ONNX graphs,
  achieved GFLOP/s, and the onnxruntime profile of where the time goes;
* ``tuning``: onnxruntime session settings on the per-frame path;
* ``precision``: int8 (static QDQ), fp16 and bf16 against fp32: latency and accuracy;
* ``memory``: cached bytes per session, server RSS with 1, 100, 1000 sessions.

Timings are medians of repeated calls after a warm-up; PyTorch and onnxruntime run
with the same thread count. ``--smoke`` runs tiny sizes once each (a test of the
code, not a measurement).
"""
