"""ROS 2 bags to a kuka_pouring dataset: reading bags (:mod:`.reader`, :mod:`.ros_types`),
decoding and aligning their streams (:mod:`.image_decode`, :mod:`.joint_signals`,
:mod:`.sync`) into one episode (:mod:`.episode`) under the validated settings of
:mod:`.conversion_spec`, appending episodes to a dataset (:mod:`.convert`; the command line is
:mod:`diffpour.real_world.convert_bags`), and synthetic bags for the tests (:mod:`.synthetic`).
"""
