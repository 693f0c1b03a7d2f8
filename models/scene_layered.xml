<!-- Layered phantom: the needle curvature changes partway through the insertion.
     Layers stacked along z (all x in [-0.1, 0.1], y in [-0.4, 0.4]):
       tissue_skin    z in [0, 0.003]    kappa  6.0 1/m
       tissue_fat     z in [0.003, 0.12] kappa  6.0 1/m  (radius 16.7 cm)
       tissue_muscle  z in [0.12, 0.40]  kappa 10.0 1/m  (radius 10 cm)
     The in-plane needle from z = 0.005 crosses z = 0.12 after about 0.13 m of insertion. -->
<mujoco model="scene_layered">
  <include file="needle.xml"/>
  <include file="common/scene_defaults.xml"/>

  <statistic center="0 0 0.2" extent="0.5"/>

  <worldbody>
    <light name="light_top" pos="0 0 -1.5" dir="0 0 1" directional="true"/>
    <geom name="tissue_skin" class="tissue" pos="0 0 0.0015" size="0.1 0.4 0.0015"
          material="skin" user="6.0"/>
    <geom name="tissue_fat" class="tissue" pos="0 0 0.0615" size="0.1 0.4 0.0585"
          material="fat" user="6.0"/>
    <geom name="tissue_muscle" class="tissue" pos="0 0 0.26" size="0.1 0.4 0.14"
          material="muscle" user="10.0"/>
    <!-- Same imaging pair as scene_homogeneous.xml (fovy in degrees). -->
    <camera name="imaging_yz" pos="1.0 0 0.2" xyaxes="0 -1 0 0 0 -1" fovy="34"/>
    <camera name="imaging_xz" pos="0 -1.0 0.2" xyaxes="-1 0 0 0 0 -1" fovy="28"/>
    <camera name="overview" pos="0.9 -0.9 -0.4" xyaxes="-0.707 -0.707 0 -0.302 0.302 -0.905"
            fovy="40"/>
  </worldbody>
</mujoco>
