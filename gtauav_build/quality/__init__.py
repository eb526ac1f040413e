"""Checks of a built dataset (`gtauav validate`)."""
