"""Shared by the examples: smoke mode (KOOPOC_SMOKE=1, used by the tests) shrinks every size."""
import os

SMOKE = os.environ.get("KOOPOC_SMOKE") == "1"


def size(full, smoke):
    return smoke if SMOKE else full
