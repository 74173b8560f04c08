"""brdpn package."""
