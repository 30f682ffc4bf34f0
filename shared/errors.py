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


class InputError(FasmError, ValueError):
    """A value handed to a function that is not one it accepts (the wrong shape, not finite, empty, unknown)."""


class RunError(FasmError, RuntimeError):
    """A run or a check could not complete as it must: a process that did not start, two computations that must
    agree and do not, a loop that made no step."""
