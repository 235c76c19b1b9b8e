"""The hardware link: CAN bus opening, streaming protocols, the real-time streamer, mocks.

Modules: :mod:`sewtwin.drivers.bus`, :mod:`sewtwin.drivers.protocols` (``dbc``, ``cia402``),
:mod:`sewtwin.drivers.safety`, :mod:`sewtwin.drivers.streamer`, :mod:`sewtwin.drivers.framelog`, :mod:`sewtwin.drivers.mock`,
:mod:`sewtwin.drivers.mock_cia402`, :mod:`sewtwin.drivers.testing`. Imports python-can, canopen, cantools,
numpy and scipy; never pybullet.
"""
