"""Locating photos that have no position: a gallery index and `gtauav locate`."""
