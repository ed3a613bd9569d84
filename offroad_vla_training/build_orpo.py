"""``python -m offroad_vla_training.build_orpo`` (also a console script, see setup.py).

The command only; what it does lives in :mod:`offroad_vla_training.records.build_orpo`.
"""
from offroad_vla_training.records.build_orpo import main

__all__ = ['main']

if __name__ == '__main__':
    raise SystemExit(main())
