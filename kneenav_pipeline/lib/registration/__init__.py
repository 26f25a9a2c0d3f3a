"""Registration of a bone point cloud to its pre-operative model (stable entry point: ``register``).

A pipeline of modules that the cloud passes once, in order:

* :mod:`.params` - the parameters and the :class:`Registration` result;
* :mod:`.model` - the model side, built once per mesh (:class:`ModelCache`): surface samples, the
  hashed oriented-pair table (:mod:`.pairs`), the mesh's ray-casting scene (exact point-to-mesh
  distances, the posed model's depth);
* :mod:`.scene` - the cloud checked (units, degeneracy), voxelized, with normals;
* :mod:`.search` - the global 2 point+normal-sets search: scene bases in the table's length band,
  a closed-form pose per matching model pair, hypotheses scored on a fixed scene subset;
* :mod:`.refine` - robust point-to-plane ICP (Tukey, scale tied to the sensor noise), and with the
  frame's depth image a second one that adds the depth points on the posed model's visible surface;
* :mod:`.confidence` - the success test's evidence (free space in the depth image, support) and
  :mod:`.uncertainty` (how tightly the confirmed surface pins the pose);
* :mod:`.rivals` - no distinct pose may fit the depth image about as well;
* :mod:`.pipeline` - ``register``, composing them.

The thesis criterion (at least ``min_inlier_ratio`` of the scene points within
``inlier_threshold_mm`` of the posed model) is kept as ``Registration.thesis_success``. Scene points
are in the camera frame (camera at the origin, looking down +z), mm. :mod:`.session` registers a
session's clouds with tracking; :mod:`.evaluation` is the thesis's marker protocol.
"""

from .model import ModelCache, PreparedModel, prepare_model
from .params import Registration, RegistrationParams
from .pipeline import register

__all__ = ["ModelCache", "PreparedModel", "Registration", "RegistrationParams", "prepare_model", "register"]
