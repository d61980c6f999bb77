"""The torch-free runtime of an exported model: its manifest (``manifest``), onnxruntime
loading and options (``loader``), the device glue between the stage graphs (``device``,
``device_graphs``), the custom deformable-sampling op (``custom_ops``) and the offline
plan through the three graphs (``offline``). Needs numpy and onnxruntime, never torch.
"""
