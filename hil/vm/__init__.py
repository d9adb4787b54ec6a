"""The throwaway QEMU guest with a real vcan0 (``guest``) and the pytest plugin that runs the
socketcan tests in it (``pytest_plugin``)."""
