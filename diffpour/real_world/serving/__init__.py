"""Serving a policy to a robot over TCP: the server (:mod:`.server`, built of :mod:`.config`,
:mod:`.validation`, :mod:`.sessions`, :mod:`.served_policy`, :mod:`.handlers`,
:mod:`.connection`, :mod:`.listener` and :mod:`.loading`), the framing and authentication
both sides share (:mod:`.wire`, :mod:`.frame_auth`), the robot-side clients
(:mod:`.policy_client`, :mod:`.safe_client`) and misbehaving clients for the fault tests
(:mod:`.fault_clients`). The command line is :mod:`diffpour.real_world.serve_policy`.
"""
