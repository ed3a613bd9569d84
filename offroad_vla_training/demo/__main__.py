"""``python -m offroad_vla_training.demo``: the end-to-end demo (see :mod:`.run`)."""
from offroad_vla_training.demo.run import main

if __name__ == '__main__':
    raise SystemExit(main())
