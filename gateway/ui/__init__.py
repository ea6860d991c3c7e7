"""The cabin UI (``hdlr-gateway ui``) and the terminal monitor's Zenoh client: a view of every
gateway on the site, built from the state keys and liveliness tokens of the Zenoh contract."""
