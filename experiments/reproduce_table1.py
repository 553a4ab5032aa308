"""Thin wrapper: ``python experiments/reproduce_table1.py [--quick] [--seeds ..] [--tasks ..] [--methods ..]``
is ``python -m prefmmt_jax.table1.cli`` with the same arguments (see its ``--help``)."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from prefmmt_jax.table1.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
