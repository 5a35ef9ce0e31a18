"""The browser client, shipped inside the package as ``dam_live.web`` (``dam-live web`` serves it)."""
