"""insgps: offline INS/GPS analysis (simulation, strapdown, EKF, observer, Rerun recordings)."""

__version__ = "0.1.0"
