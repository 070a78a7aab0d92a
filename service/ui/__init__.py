"""`seedloc ui`: the cart's web page, a zenoh client of the daemon (docs/ui.md)."""
