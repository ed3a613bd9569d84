"""``python -m offroad_vla_training.sft`` (also a console script, see setup.py).

The command only; what it does lives in :mod:`offroad_vla_training.training.sft`.
"""
from offroad_vla_training.training.sft import main

__all__ = ['main']

if __name__ == '__main__':
    raise SystemExit(main())
