<!-- Shared pieces of every needlesim scene: user-data sizes, render buffer, default classes
     and materials for tissue, obstacles and the target. Included by models/scene_*.xml. -->
<mujoco model="needlesim_scene_defaults">
  <compiler angle="radian" autolimits="true"/>

  <!-- geom user[0] = needle curvature kappa in that tissue (1/m), read on tissue_* geoms;
       site user[0] = target tolerance (m), read on the site named "target". -->
  <size nuser_geom="1" nuser_site="1"/>

  <visual>
    <!-- Offscreen buffer large enough for imaging at up to 1920 x 1440 px. -->
    <global offwidth="1920" offheight="1440"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.5 0.5 0.5"/>
  </visual>

  <default>
    <default class="tissue">
      <!-- Kinematic scene: nothing collides. Group 1 = tissue, hidden in imaging renders. -->
      <geom type="box" contype="0" conaffinity="0" group="1" density="0"/>
    </default>
    <default class="obstacle">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <default class="target">
      <site type="sphere" group="2" rgba="0.1 0.9 0.2 0.6"/>
    </default>
  </default>

  <asset>
    <material name="skin" rgba="0.85 0.7 0.6 0.15"/>
    <material name="fat" rgba="0.95 0.85 0.5 0.12"/>
    <material name="muscle" rgba="0.6 0.35 0.35 0.12"/>
    <material name="gel" rgba="0.6 0.8 0.95 0.12"/>
    <material name="vessel" rgba="0.2 0.3 0.9 1"/>
    <material name="bone" rgba="0.92 0.9 0.82 1"/>
    <material name="organ" rgba="0.55 0.4 0.25 1"/>
  </asset>
</mujoco>
