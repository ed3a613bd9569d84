"""``python -m offroad_vla_training.tiny_model`` (also a console script, see setup.py).

The command only; what it does lives in :mod:`offroad_vla_training.training.tiny_model`.
"""
from offroad_vla_training.training.tiny_model import main

__all__ = ['main']

if __name__ == '__main__':
    raise SystemExit(main())
