"""Everything that crosses the process boundary: the simulated swarm, MAVLink, geodesy, MCAP.

`link` imports none of the project's other packages.
"""
