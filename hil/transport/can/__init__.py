"""The CAN bus: configuration (``config``), back-ends behind one interface (``bus``) and captures
(``capture``)."""
