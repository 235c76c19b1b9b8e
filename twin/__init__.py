"""sewtwin planning, PyBullet twin and CLI (package ``twin``).

Importing ``twin`` is light: numpy and scipy only. pybullet is imported only by
:mod:`twin.sim`.
"""

__version__ = "0.1.0"
