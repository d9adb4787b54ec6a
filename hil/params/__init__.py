"""Live parameters: the declarations (``declarations``), the service every node runs
(``service``) and its client (``client``)."""
