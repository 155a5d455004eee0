"""Counting the trainer's chunk compilations (the one-compile-per-experiment guard)."""

import logging

import jax


def count_chunk_compiles(fn):
    """``(fn(), number of chunk-function compilations while it ran)``, from jax's compile log."""
    names = []

    class Handler(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Finished XLA compilation of jit(") and "chunk" in msg:
                names.append(msg)

    handler = Handler()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            out = fn()
    finally:
        logger.removeHandler(handler)
    return out, len(names)
