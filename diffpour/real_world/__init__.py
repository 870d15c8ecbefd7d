"""The real robot's side of the project: serving a policy (:mod:`.serving`, command line
:mod:`.serve_policy`) and converting ROS 2 bags into a dataset (:mod:`.bags`, command line
:mod:`.convert_bags`)."""
