<!-- Homogeneous tissue for the paper's case (model.md section 4 read in centimetres):
     kappa = 6.0 1/m (radius 16.7 cm), insertion up to 0.4 m from z = 0.005 m.
     With the plane regulated (gamma -> 0) the tip keeps turning in the y-z plane on a
     16.7 cm circle; after 0.4 m it is near y = -0.29 m, z = 0.12 m (y > 0 if gamma -> pi),
     hence the block is 0.8 m wide in y. No obstacles, no target. -->
<mujoco model="scene_homogeneous">
  <include file="needle.xml"/>
  <include file="common/scene_defaults.xml"/>

  <statistic center="0 0 0.2" extent="0.5"/>

  <worldbody>
    <light name="light_top" pos="0 0 -1.5" dir="0 0 1" directional="true"/>
    <!-- x in [-0.1, 0.1], y in [-0.4, 0.4], z in [0, 0.4] -->
    <geom name="tissue_gel" class="tissue" pos="0 0 0.2" size="0.1 0.4 0.2" material="gel"
          user="6.0"/>
    <!-- Imaging pair (biplane), 1 m from the tissue centre. fovy is in degrees in MJCF
         whatever the compiler angle. imaging_yz looks along -x (image right = -y,
         image up = -z: skin at the top); imaging_xz looks along +y (image right = -x). -->
    <camera name="imaging_yz" pos="1.0 0 0.2" xyaxes="0 -1 0 0 0 -1" fovy="34"/>
    <camera name="imaging_xz" pos="0 -1.0 0.2" xyaxes="-1 0 0 0 0 -1" fovy="28"/>
    <camera name="overview" pos="0.9 -0.9 -0.4" xyaxes="-0.707 -0.707 0 -0.302 0.302 -0.905" fovy="40"/>
  </worldbody>
</mujoco>
