"""How the rig's processes talk: Zenoh sessions, the topic registry, the message codecs, the
secure profile, and the CAN bus (``hil.transport.can``)."""
