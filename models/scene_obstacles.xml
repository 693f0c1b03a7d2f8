<!-- Obstacles near (not in) the plane x = 0 and a target in it.
     Tissue: tissue_gel, x in [-0.1, 0.1], y in [-0.3, 0.3], z in [0, 0.35], kappa 4.0 1/m
     (radius 25 cm, so that a needle turning in the plane reaches z = 0.25 m).
     Target: site "target" at (0, -0.149, 0.246), tolerance 3 mm (site user[0]); it lies on the
     path of the reference run in models/README.md (baseline controller, true kappa, triple pole
     at -20 1/m, from x = 3 mm, beta = 0.15, gamma = 0 at z = 0.005), which passes within 1 mm.
     Obstacles are all at least 2 cm from the plane x = 0; that run stays within |x| < 9 mm. -->
<mujoco model="scene_obstacles">
  <include file="needle.xml"/>
  <include file="common/scene_defaults.xml"/>

  <statistic center="0 -0.1 0.17" extent="0.4"/>

  <worldbody>
    <light name="light_top" pos="0 0 -1.5" dir="0 0 1" directional="true"/>
    <geom name="tissue_gel" class="tissue" pos="0 0 0.175" size="0.1 0.3 0.175" material="gel"
          user="4.0"/>
    <!-- Vessel along y at x = +0.025 (surface 2.2 cm from the plane), z = 0.12. -->
    <geom name="obstacle_vessel" class="obstacle" type="capsule" size="0.003"
          fromto="0.025 -0.25 0.12 0.025 0.05 0.12" material="vessel"/>
    <!-- Bone block, near face at x = -0.03. -->
    <geom name="obstacle_bone" class="obstacle" type="box" pos="-0.04 -0.05 0.1"
          size="0.01 0.03 0.02" material="bone"/>
    <!-- Organ beside the target, near face at x = -0.03. -->
    <geom name="obstacle_organ" class="obstacle" type="ellipsoid" pos="-0.05 -0.15 0.2"
          size="0.02 0.04 0.03" material="organ"/>
    <site name="target" class="target" pos="0 -0.149 0.246" size="0.003" user="0.003"/>
    <!-- Imaging pair, 0.8 m from the tissue centre (fovy in degrees). -->
    <camera name="imaging_yz" pos="0.8 -0.05 0.17" xyaxes="0 -1 0 0 0 -1" fovy="34"/>
    <camera name="imaging_xz" pos="0 -0.9 0.17" xyaxes="-1 0 0 0 0 -1" fovy="28"/>
    <camera name="overview" pos="0.7 -0.7 -0.3" xyaxes="-0.651 -0.759 0 -0.333 0.285 -0.899"
            fovy="40"/>
  </worldbody>
</mujoco>
