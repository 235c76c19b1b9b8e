"""sewtwin planning, PyBullet twin and CLI (package ``sewtwin``).

Importing ``twin`` is light: numpy and scipy only. pybullet is imported only by
:mod:`sewtwin.sim`.
"""

__version__ = "0.1.0"
