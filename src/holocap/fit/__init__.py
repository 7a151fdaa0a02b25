"""Fitting the HumanModel and cameras to observations: energies and the staged solver."""
