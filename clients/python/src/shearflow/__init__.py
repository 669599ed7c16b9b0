"""Python client of the shearflow service (`shearflow up`): submit cases, follow runs over
server-sent events, fetch their outputs, run parameter sweeps.

    import shearflow

    with shearflow.Client("http://127.0.0.1:8640") as client:
        run = client.submit("examples/newtonian-startup.toml")
        run.wait()
        print(run.state, run.series().tail())

See clients/python/README.md.
"""

from ._client import Client, Event, Run, __version__
from ._errors import ApiError, ConnectionLost, IntegrityError, Problem, ShearflowError
from ._sweep import Sweep

__all__ = [
    "ApiError",
    "Client",
    "ConnectionLost",
    "Event",
    "IntegrityError",
    "Problem",
    "Run",
    "ShearflowError",
    "Sweep",
    "__version__",
]
