"""The hardware link: CAN bus opening, streaming protocols, the real-time streamer, mocks.

Modules: :mod:`drivers.bus`, :mod:`drivers.protocols` (``dbc``, ``cia402``),
:mod:`drivers.safety`, :mod:`drivers.streamer`, :mod:`drivers.framelog`, :mod:`drivers.mock`,
:mod:`drivers.mock_cia402`, :mod:`drivers.testing`. Imports python-can, canopen, cantools,
numpy and scipy; never pybullet.
"""
