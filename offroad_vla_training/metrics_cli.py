"""``python -m offroad_vla_training.metrics_cli`` (also a console script, see setup.py).

The command only; what it does lives in :mod:`offroad_vla_training.evaluation.metrics_cli`.
"""
from offroad_vla_training.evaluation.metrics_cli import main

__all__ = ['main']

if __name__ == '__main__':
    raise SystemExit(main())
