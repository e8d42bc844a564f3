"""The world as physics sees it: vehicle and fault parameters, the plant, disturbances, frames,
and the paper's closed-form analysis.

Owns: :mod:`.params` (Table 1 and the fault, noise and wind parameters as frozen dataclasses),
:mod:`.plant` (eqs (1)-(5): rigid body, VPP thrust and torque, servos, central motor, ground
contact; scalar and batch, numba), :mod:`.disturbance` (wind, gusts, kicks), :mod:`.analysis`
(eqs (10)-(26): equilibrium, r*, c†, admissible intervals, linearisation, T(ψ)) and
:mod:`.frames` (the paper's z-up frame against NED/FRD and WGS-84 lat/lon, in one place).

Must not import: any other layer of cvpp_sitl, pymavlink, python-control or sockets. Pure: time
and randomness come in as arguments.
"""
