"""Force analysis of pouring demonstrations (thesis sections 4.3, 5.1, 5.2).

- ``segmentation``: motion onset, pour start and pour end from joint torques;
  ``segment_dataset`` is its command line over a whole dataset
  (``python -m diffpour.force.segment_dataset dataset=...``).
- ``wrench``: mass change from the estimated end-effector wrench (Table 5.1) and the pouring
  ratio rho (equation 4.1).
- ``gravity``: gravity torque / inverse dynamics of the iiwa 7 (MuJoCo) and the residual torque
  ``residual_torque(robot_state, joint_torque)``.
- ``payload``: held mass from the residual torque through the arm Jacobian.
- ``load``: the load torque of an arm (gravity residual, inverse dynamics, or ``servo``: the
  control periods replayed with the simulator's position servo and the arm's dynamics).
- ``progress``: held mass of both arms, poured fraction and rho from joint torques, step by
  step from past steps only, so that it can run online as it runs offline.
- ``tool``: the tool on each flange (the simulator's gripper, none, or a lab's) for the model.
- ``ground_truth``: what a simulated dataset records as truth (key events from its phase
  labels, the held mass); ``evaluation``: the scores against it; ``plots``: the figures.
  (The notebook's dataset is made by :mod:`diffpour.dataset.demo_data`.)
"""
