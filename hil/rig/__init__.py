"""The rig's processes: the node lifecycle, the four nodes (plant, controller, driver, devices),
the launcher's supervisor, the recorder and the status monitor."""
