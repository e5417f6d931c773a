"""Benchmarks behind `lcd bench` (bench.py) and the PyTorch reference model (torch_reference.py)."""
