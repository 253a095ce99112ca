"""Covert power allocation, detection, the ground network model, the CU loop and the CLI."""
