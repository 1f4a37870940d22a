"""CUDA backend (csrc/): built ahead of time by setup.py or JIT-compiled on first use."""
