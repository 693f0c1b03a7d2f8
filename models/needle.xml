<!-- Bevel-tip needle for needlesim: a kinematic (mocap-driven) tip and shaft.
     Everything is placed by needlesim/scene.py; nothing here collides or has dynamics.
     Numbers and their sources: models/README.md. -->
<mujoco model="needle">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="needle">
      <geom contype="0" conaffinity="0" group="0" density="0"/>
      <site group="4"/>
      <default class="needle_tip">
        <!-- Tip marker radius 1.5 mm: exaggerated (a real 21G needle is 0.41 mm in radius)
             so that the tip spans several pixels in the imaging cameras; see README. -->
        <geom type="sphere" size="0.0015" material="needle_tip"/>
      </default>
      <default class="needle_shaft">
        <!-- 0.4 mm radius (21G, 0.82 mm diameter); half-length 5 mm: a 1 cm segment. -->
        <geom type="capsule" size="0.0004 0.005" material="needle_shaft"/>
      </default>
      <default class="needle_probe">
        <!-- Query point for layer and clearance look-ups; never rendered (group 5). -->
        <geom type="sphere" size="0.0001" group="5" rgba="0 0 0 0"/>
      </default>
    </default>
  </default>

  <asset>
    <!-- Pure red and fully emissive: renders as a flat saturated red whatever the lighting,
         which is what needlesim/imaging.py thresholds on. Nothing else in a scene is red. -->
    <material name="needle_tip" rgba="1 0 0 1" emission="1" specular="0" shininess="0"/>
    <material name="needle_shaft" rgba="0.75 0.75 0.8 1" specular="0.5" shininess="0.5"/>
  </asset>

  <worldbody>
    <body name="needle_tip" mocap="true" childclass="needle">
      <site name="tip_site" type="sphere" size="0.0005"/>
      <geom name="needle_tip_marker" class="needle_tip"/>
    </body>
    <body name="needle_probe" mocap="true" childclass="needle">
      <geom name="needle_probe_point" class="needle_probe"/>
    </body>
    <!-- Shaft: a pool of 48 one-centimetre capsules (0.48 m of needle), placed along the
         inserted path by Scene.set_shaft; unused segments are parked at z = -1 m. -->
    <body name="needle_shaft_00" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_00_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_01" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_01_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_02" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_02_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_03" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_03_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_04" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_04_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_05" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_05_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_06" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_06_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_07" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_07_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_08" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_08_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_09" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_09_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_10" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_10_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_11" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_11_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_12" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_12_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_13" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_13_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_14" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_14_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_15" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_15_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_16" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_16_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_17" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_17_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_18" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_18_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_19" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_19_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_20" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_20_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_21" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_21_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_22" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_22_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_23" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_23_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_24" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_24_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_25" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_25_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_26" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_26_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_27" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_27_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_28" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_28_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_29" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_29_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_30" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_30_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_31" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_31_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_32" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_32_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_33" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_33_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_34" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_34_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_35" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_35_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_36" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_36_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_37" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_37_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_38" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_38_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_39" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_39_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_40" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_40_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_41" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_41_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_42" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_42_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_43" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_43_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_44" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_44_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_45" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_45_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_46" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_46_capsule" class="needle_shaft"/>
    </body>
    <body name="needle_shaft_47" mocap="true" pos="0 0 -1">
      <geom name="needle_shaft_47_capsule" class="needle_shaft"/>
    </body>
  </worldbody>
</mujoco>
