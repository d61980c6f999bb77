"""Datasets, numpy only: the synthetic driving world (``resworld_data.world``), the
nuScenes tables and keyframe inputs (``resworld_data.nuscenes``) and the training and
evaluation samples of an on-disk synthetic dataset (``resworld_data.samples``). Never
imports torch, onnx, the service or the clients.
"""
