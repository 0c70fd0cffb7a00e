"""What differs between the Pythons visform supports (3.10 to 3.13).

``tomllib`` is in the standard library from 3.11; on 3.10 its original, ``tomli`` (the same API and
errors, a conditional dependency in pyproject.toml), stands in. Import it from here:
``from visform._compat import tomllib``.
"""

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (ROS 2 Humble's)
    import tomli as tomllib  # pyright: ignore[reportMissingImports]  (installed on 3.10 only)

__all__ = ["tomllib"]
