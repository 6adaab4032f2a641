"""Test support for the PyBullet plant: the robot's links as shapely geometry (an oracle
independent of kcpmpc's own footprint code)."""
import shapely


def link_boxes(plant):
    """The robot's links' planar bounding boxes (PyBullet's AABBs) as one shapely geometry."""
    p = plant.p
    boxes = [p.getAABB(plant.robot, j, physicsClientId=plant.client)
             for j in range(-1, p.getNumJoints(plant.robot, physicsClientId=plant.client))]
    return shapely.union_all([shapely.box(lo[0], lo[1], hi[0], hi[1]) for lo, hi in boxes
                              if hi[0] - lo[0] > 1e-6])
