"""What the vehicle and its companion share: the contract both sides of the link agree on.

Below ``sim_vehicle`` and ``companion`` alike, so that an on-board program needs no
simulator code to fly. numpy, pymap3d, pymavlink and ``missions`` only (never torch).

- ``payload``: the payload's MAVLink messages (gas readings, nearest object, neighbours):
  the ``encode_*`` writers and ``PayloadDecoder``, the contract's one reader.
- ``geodesy``: ``GeodeticFrame``, the mission's local ENU frame around a WGS-84 origin.
- ``plume``: gas concentration fields (isotropic, Gaussian) and the arrival level.
- ``sensors``: gas-sensor layouts on the body and their noise, which the simulated vehicle
  and the companion's virtual gas sensor both sample.
- ``mission``: a MAVLink mission item (the autopilot's fence travels as one) and its reader.
- ``arrays``: the array aliases and shape checks those modules share.
"""
