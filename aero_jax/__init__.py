"""aero_jax: the Quanser Aero 2 pitch task, its problem formulations and SB3-faithful PPO in JAX."""

from importlib import metadata as _metadata


def _version() -> str:
    """The installed distribution's version; in a source checkout that is not installed, the
    ``version`` of the ``pyproject.toml`` beside the package (``0+unknown`` without one)."""
    try:
        return _metadata.version("aero_jax")
    except _metadata.PackageNotFoundError:
        import tomllib
        from pathlib import Path

        pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
        try:
            return tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "0+unknown"


__version__ = _version()
