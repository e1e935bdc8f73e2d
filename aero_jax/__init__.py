"""aero_jax: the Quanser Aero 2 pitch task, its problem formulations and SB3-faithful PPO in JAX.

From Python (``docs/python-api.md``)::

    import aero_jax
    trained = aero_jax.train("new_setting+action_penalty", seeds=2, steps=100_000)
    print(aero_jax.evaluate(trained.policy(seed=0), episodes=5))
    aero_jax.save(trained, "runs/mine")

``train``, ``evaluate``, ``save``, ``load`` (and ``Trained``, ``Evaluation``) are
:mod:`aero_jax.api`'s, imported on first use: ``import aero_jax.env`` starts no JAX program and
loads no plotting or checkpoint library.
"""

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

_API = ("train", "evaluate", "save", "load", "Trained", "Evaluation")
__all__ = list(_API)


def __getattr__(name):
    if name in _API:
        from aero_jax import api

        return getattr(api, name)
    raise AttributeError(f"module 'aero_jax' has no attribute {name!r}")
