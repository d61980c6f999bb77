"""The ResWorld inference service: FastAPI + onnxruntime, per-session history, batching.

``create_app(Settings(model_dir=...))`` builds an app (``service.app``); the wire
models are in ``service.schemas``; ``docs/api.md`` is the contract. Torch-free.
"""
