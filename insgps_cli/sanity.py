"""Former name of :mod:`insgps_cli.validate` (the load-time validation stage), kept so that code
importing ``insgps_cli.sanity`` keeps working."""

from .validate import *  # noqa: F401,F403
from .validate import (Finding, SanityReport, Validation, _gaps, _runs, check_log, reader_warnings,  # noqa: F401
                       run_checks, validate)
