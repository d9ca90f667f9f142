<!--
  maic-jax Panda: our own MJCF of the Franka Emika Panda torque plant.

  Kinematics: Franka's modified (Craig) DH table. Each body frame is the DH frame i:
    T_{i-1,i} = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i)
  so a body sits at pos = RotX(alpha) (a, 0, d), rotated by RotX(alpha), hinge about its z.
  Inertials: franka_ros / MuJoCo Menagerie values, expressed in the DH frames.
  gravcomp="1" on the arm links emulates the FCI: the robot compensates gravity from its
  nominal model; bodies it does not know (payloads) get no compensation.
  Armature 0.1 (reflected rotor inertia, Menagerie's value); no joint damping: friction is
  an optional plant term (Gaz et al.), unknown to the controllers.
  Geometry: capsules only (cheap for MJX and for ray-cast images); contacts are disabled.
-->
<mujoco model="maic_panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <visual>
    <rgba haze="0 0 0 1"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <quality shadowsize="0"/>
    <global offwidth="128" offheight="128"/>
  </visual>
  <asset>
    <material name="arm" rgba="1 1 1 1" specular="0" shininess="0"/>
    <material name="base" rgba="0.8 0.8 0.8 1" specular="0" shininess="0"/>
  </asset>
  <default>
    <joint type="hinge" axis="0 0 1" armature="0.1" damping="0"/>
    <geom type="capsule" material="arm" contype="0" conaffinity="0" density="0"/>
    <motor ctrllimited="true"/>
  </default>
  <worldbody>
    <!-- front camera: 0.8 m in front of the reaching workspace (its centre is near x = 0.3 m), at x = 1.1 m, looking back along -x at the robot -->
    <camera name="front" mode="fixed" pos="1.1 0.1 0.5" xyaxes="0 1 0 0 0 1" fovy="60"/>
    <body name="link0">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769"
                fullinertia="0.00315 0.00388 0.004285 8.29e-7 1.5e-4 8.23e-6"/>
      <geom name="link0_geom" type="cylinder" fromto="0 0 0 0 0 0.14" size="0.07" material="base"/>
      <body name="link1" gravcomp="1" pos="0 0 0.333">
        <joint name="joint1" range="-2.8973 2.8973"/>
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -1.39e-4 0.006772 0.019169"/>
        <geom name="link1_geom" fromto="0 0 -0.19 0 0 0" size="0.06"/>
        <body name="link2" gravcomp="1" axisangle="1 0 0 -1.5707963267948966">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 7.04e-4"/>
          <geom name="link2_geom" fromto="0 0 0 0 -0.316 0" size="0.06"/>
          <body name="link3" gravcomp="1" pos="0 -0.316 0" axisangle="1 0 0 1.5707963267948966">
            <joint name="joint3" range="-2.8973 2.8973"/>
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <geom name="link3_geom" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" gravcomp="1" pos="0.0825 0 0" axisangle="1 0 0 1.5707963267948966">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <geom name="link4_geom" fromto="0 0 0 -0.0825 0.384 0" size="0.055"/>
              <body name="link5" gravcomp="1" pos="-0.0825 0.384 0" axisangle="1 0 0 -1.5707963267948966">
                <joint name="joint5" range="-2.8973 2.8973"/>
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 2.29e-4"/>
                <geom name="link5_geom" fromto="0 0 -0.12 0 0 0" size="0.045"/>
                <body name="link6" gravcomp="1" axisangle="1 0 0 1.5707963267948966">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 1.09e-4 -0.001158 3.41e-4"/>
                  <geom name="link6_geom" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" gravcomp="1" pos="0.088 0 0" axisangle="1 0 0 1.5707963267948966">
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -4.28e-4 -0.001196 -7.41e-4"/>
                    <geom name="link7_geom" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <site name="flange" pos="0 0 0.107" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="tau2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="tau3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="tau4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="tau5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="tau6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="tau7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
</mujoco>
