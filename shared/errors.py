"""The one exception family of FASM: every message names the bad value and what was expected."""


class FasmError(Exception):
    """Base of every error FASM raises on purpose."""


class ConfigError(FasmError, ValueError):
    """A scenario, parameter or command-line value is missing, unknown or out of range."""


class ModelError(FasmError):
    """The robot model cannot be found or does not have what was asked of it."""


class ObserverError(FasmError, ValueError):
    """Observer gains or bounds that cannot give a valid error bound."""


class SolverError(FasmError):
    """The QP solver could not be set up (a failed solve is not an error: the controller brakes)."""


class WireError(FasmError, ValueError):
    """A key expression, liveliness token, attachment or payload that does not follow a peer's wire contract."""
