"""Deprecated alias of :mod:`prefmmt_jax.table1` (the Table 1 package's old name).

``import prefmmt_jax.experiments.X`` keeps working for one release and warns; new code imports
``prefmmt_jax.table1``. Each submodule name maps to the very module object of the new package.
"""
import importlib
import pkgutil
import sys
import warnings

from prefmmt_jax import table1 as _table1

warnings.warn("prefmmt_jax.experiments is renamed prefmmt_jax.table1; the old name goes in the "
              "next release", DeprecationWarning, stacklevel=2)

for _m in pkgutil.iter_modules(_table1.__path__):
    sys.modules[f"{__name__}.{_m.name}"] = importlib.import_module(f"{_table1.__name__}.{_m.name}")
