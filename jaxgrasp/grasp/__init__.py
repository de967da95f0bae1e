"""jaxgrasp.grasp: grasp detection on a point cloud (meters, the cloud's frame).

gripper         the Robotiq 2F-85 as GPD hand geometry, its contact points, converters
candidates      GPD's candidate search (with candidates_filters: its hand search)
gpd_image       GPD's 15-channel image of one grasp (gpd_pixels: its per-pixel updates;
                gpd_images: many hands at once, the shadow points)
gpd_net, pointnet, antipodal   the scorers' models and qualities
scorers         the scorer registry: name -> score function, weights, the paper's W_u
detect          detect_grasps(points, std, DetectConfig): candidates -> scorer -> top K ->
                Algorithm 1, one call
contact_box     the box spanned by a grasp's 8 contact points
rescore         Algorithm 1: S' = S - W_u * sum of the std inside each grasp's box
robust          the robust score over the MC samples
checks          input checks of the public entry points
buckets         padded sizes (few compiled shapes)
grasp_json      the Grasp JSON and the text table
"""

from jaxgrasp.grasp.detect import DetectConfig, GraspResult, detect_grasps
from jaxgrasp.grasp.scorers import SCORERS, default_w_u, load_scorer, register_scorer

__all__ = ["SCORERS", "DetectConfig", "GraspResult", "default_w_u", "detect_grasps",
           "load_scorer", "register_scorer"]  # fmt: skip
