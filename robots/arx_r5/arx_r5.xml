<!--
  ARX-R5-like 6-DoF arm with a parallel two-finger gripper (MJCF).

  Written for this project from the numbers in ARX_R5_FACTS.md; every parameter
  and its source is tabled in robots/arx_r5/README.md. The URDF arx_r5.urdf
  describes the same chain and inertials; tests/robots checks that they agree.

  Frames: body poses equal the URDF joint origins. Joint 3 and joint 6 origins
  carry rpy (pi, 0, 0), written here as quat "0 1 0 0".

  Collision filtering: every robot geom has contype=2 conaffinity=1, so robot
  geoms never touch each other but do touch scene geoms with the default
  contype=conaffinity=1 (floor, table, objects).

  Attachable: only the arm lives under worldbody (root body base_link at the
  origin); no floor, lights or cameras.
-->
<mujoco model="arx_r5">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <default>
    <default class="arx_r5">
      <geom contype="2" conaffinity="1" condim="3" friction="0.8 0.02 0.0001"
            solref="0.005 1" solimp="0.95 0.99 0.001" rgba="0.22 0.22 0.24 1"/>
      <joint type="hinge" limited="true" actuatorgravcomp="true"/>
      <default class="big_joint">
        <joint armature="0.1" damping="1" frictionloss="0"/>
      </default>
      <default class="wrist_joint">
        <joint armature="0.05" damping="1"/>
      </default>
      <default class="hand_joint">
        <joint armature="0.02" damping="0.5"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.044" armature="0.01" damping="10"/>
        <geom type="box" condim="4" friction="1.5 0.02 0.0001" solref="0.004 1"
              solimp="0.95 0.99 0.001" rgba="0.75 0.75 0.78 1"/>
      </default>
      <site group="4" rgba="1 0 0 1" size="0.004"/>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="arx_r5" gravcomp="1">
      <inertial pos="0 0 0.03" mass="0.423" diaginertia="3.77e-4 3.77e-4 5.29e-4"/>
      <geom name="base_link_geom" type="cylinder" pos="0 0 0.028" size="0.05 0.028"/>

      <body name="link1" pos="0 0 0.0565" gravcomp="1">
        <inertial pos="0.01 0 0.025" mass="0.097" diaginertia="5.0e-5 5.0e-5 5.9e-5"/>
        <joint name="joint1" class="big_joint" axis="0 0 1" range="-3.14 2.618" actuatorfrcrange="-28 28"/>
        <geom name="link1_geom" type="cylinder" pos="0.01 0 0.02" size="0.038 0.02"/>

        <body name="link2" pos="0.02 0 0.047" gravcomp="1">
          <inertial pos="-0.132 0 0" mass="1.148" diaginertia="5.17e-4 6.93e-3 6.93e-3"/>
          <joint name="joint2" class="big_joint" axis="0 1 0" range="-0.05 3.5" actuatorfrcrange="-28 28"/>
          <geom name="link2_hub" type="cylinder" quat="0.7071068 0.7071068 0 0" size="0.035 0.04"/>
          <geom name="link2_geom" type="capsule" fromto="-0.03 0 0 -0.234 0 0" size="0.028"/>

          <body name="link3" pos="-0.264 0 0" quat="0 1 0 0" gravcomp="1">
            <inertial pos="0.12 0 -0.03" mass="0.741" diaginertia="2.32e-4 3.98e-3 3.98e-3"/>
            <joint name="joint3" class="big_joint" axis="0 1 0" range="-0.1 3.2" actuatorfrcrange="-28 28"/>
            <geom name="link3_hub" type="cylinder" quat="0.7071068 0.7071068 0 0" size="0.032 0.035"/>
            <geom name="link3_geom" type="capsule" fromto="0.03 0 -0.01 0.215 0 -0.055" size="0.024"/>

            <body name="link4" pos="0.245 0 -0.06" gravcomp="1">
              <inertial pos="0.034 0 -0.043" mass="0.117" diaginertia="1.0e-4 1.0e-4 6.0e-5"/>
              <joint name="joint4" class="wrist_joint" axis="0 1 0" range="-1.6 1.55" actuatorfrcrange="-10 10"/>
              <geom name="link4_geom" type="capsule" fromto="0 0 0 0.06775 0 -0.06" size="0.026"/>

              <body name="link5" pos="0.06775 -5e-05 -0.0865" gravcomp="1">
                <inertial pos="0.015 0 0.045" mass="0.635" diaginertia="5.7e-4 5.7e-4 2.86e-4"/>
                <joint name="joint5" class="wrist_joint" axis="0 0 1" range="-1.57 1.57" actuatorfrcrange="-10 10"/>
                <geom name="link5_geom" type="cylinder" pos="0.005 0 0.04" size="0.03 0.035"/>

                <body name="link6" pos="0.02895 0 0.0865" quat="0 1 0 0" gravcomp="1">
                  <inertial pos="0.05 0 0" mass="0.5" diaginertia="3.7e-4 5.2e-4 6.8e-4"/>
                  <joint name="joint6" class="hand_joint" axis="1 0 0" range="-2.0 2.0" actuatorfrcrange="-10 10"/>
                  <geom name="link6_geom" type="box" pos="0.045 0 0" size="0.045 0.05 0.025"/>
                  <site name="tcp" pos="0.155 0 0"/>

                  <body name="finger_left_link" pos="0.09 0 0" gravcomp="1">
                    <inertial pos="0.045 0.005 0" mass="0.04" diaginertia="1.81e-6 1.33e-5 1.25e-5"/>
                    <joint name="finger_left" class="finger" axis="0 1 0"/>
                    <geom name="finger_left_pad" class="finger" pos="0.045 0.005 0" size="0.045 0.005 0.012"/>
                  </body>
                  <body name="finger_right_link" pos="0.09 0 0" gravcomp="1">
                    <inertial pos="0.045 -0.005 0" mass="0.04" diaginertia="1.81e-6 1.33e-5 1.25e-5"/>
                    <joint name="finger_right" class="finger" axis="0 -1 0"/>
                    <geom name="finger_right_pad" class="finger" pos="0.045 -0.005 0" size="0.045 0.005 0.012"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- Gripper width (m) = left finger travel + right finger travel. -->
    <fixed name="gripper_width">
      <joint joint="finger_left" coef="1"/>
      <joint joint="finger_right" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="finger_coupling" joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0"
           solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="act_joint1" joint="joint1" kp="80" kv="2" ctrlrange="-3.14 2.618" forcerange="-28 28"/>
    <position name="act_joint2" joint="joint2" kp="70" kv="2" ctrlrange="-0.05 3.5" forcerange="-28 28"/>
    <position name="act_joint3" joint="joint3" kp="70" kv="2" ctrlrange="-0.1 3.2" forcerange="-28 28"/>
    <position name="act_joint4" joint="joint4" kp="30" kv="1" ctrlrange="-1.6 1.55" forcerange="-10 10"/>
    <position name="act_joint5" joint="joint5" kp="30" kv="1" ctrlrange="-1.57 1.57" forcerange="-10 10"/>
    <position name="act_joint6" joint="joint6" kp="20" kv="0.7" ctrlrange="-2.0 2.0" forcerange="-10 10"/>
    <!-- ctrl = total gripper width (m); force (N) acts on each finger through the tendon. -->
    <position name="act_gripper" tendon="gripper_width" kp="400" ctrlrange="0 0.088" forcerange="-10 10"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0.251 0.314 0 0 0 0.044 0.044" ctrl="0 0.251 0.314 0 0 0 0.088"/>
  </keyframe>
</mujoco>
