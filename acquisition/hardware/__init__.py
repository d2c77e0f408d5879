"""Real rigs: the original firmware's ``uno32`` backend, the framed host-control ``link``
backend, pseudo-terminal emulators of both (``emulator``), camera capture beside the control
loop (``capture``), and real-time scheduling of the serial thread (``scheduling``)."""
