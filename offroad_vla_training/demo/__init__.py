"""The end-to-end demo behind ``make demo`` (``python -m offroad_vla_training.demo``)."""
