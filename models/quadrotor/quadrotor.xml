<mujoco model="quadrotor">
  <!--
    Compact, ducted-style X-configuration quadrotor, 1.0 kg class, 3.5-inch rotors.
    Every number here is listed with its unit and source in README.md and must
    agree with controllers/vehicle.py (QuadrotorParams); mjsim/assembly.py reads
    the compiled model back and refuses to run on a mismatch.

    Body frame: origin at the centre of mass, x forward, z up.
    Rotor k sits at azimuth 45 + 90 k deg, arm length 0.075 m; spin directions
    (+1 = counter-clockwise seen from above) are +1, -1, +1, -1. A CCW rotor's
    reaction torque on the body is clockwise, so gear[5] = -spin * 0.012 m.
    Rotor tips (the duct discs) reach 0.075 + 0.045 = 0.12 m from the body axis.
  -->
  <compiler autolimits="true" angle="radian"/>

  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <default class="quadrotor">
      <!-- The body's mass and inertia come from its <inertial>; geoms carry none. -->
      <geom mass="0"/>
      <site group="5" size="0.005" rgba="1 0.2 0.2 1"/>
      <motor ctrllimited="true" ctrlrange="0 10.5"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
      </default>
      <default class="collision">
        <geom group="3" rgba="0.6 0.6 0.9 0.4"/>
        <default class="rotor">
          <!-- The duct envelope: radius = QuadrotorParams.rotor_radius, 20 mm tall. -->
          <geom type="cylinder" size="0.045 0.01"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <material name="carbon" rgba="0.12 0.12 0.13 1" specular="0.4" shininess="0.3"/>
    <material name="battery" rgba="0.85 0.45 0.1 1" specular="0.2"/>
    <material name="electronics" rgba="0.1 0.35 0.15 1" specular="0.3"/>
    <material name="motor" rgba="0.55 0.57 0.6 1" specular="0.8" shininess="0.6"/>
    <material name="duct" rgba="0.15 0.15 0.17 0.3" specular="0.3"/>
    <material name="prop_ccw" rgba="0.2 0.5 0.9 0.45"/>
    <material name="prop_cw" rgba="0.9 0.3 0.2 0.45"/>
    <material name="hardpoint" rgba="0.95 0.85 0.2 1" specular="0.6"/>
  </asset>

  <worldbody>
    <body name="quadrotor" pos="0 0 0.1" childclass="quadrotor">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.002 0.002 0.0025"/>
      <camera name="track" mode="track" pos="-1.2 0 0.6" xyaxes="0 -1 0 0.45 0 0.9"/>

      <!-- Visual: frame plate, arms, motors, ducts with spinning-prop discs, flight stack,
           battery, companion computer, hardpoint mount. -->
      <geom name="plate" class="visual" type="box" size="0.045 0.035 0.003" pos="0 0 -0.01" material="carbon"/>
      <geom class="visual" type="capsule" size="0.006" fromto="0 0 -0.01 0.053033 0.053033 -0.01" material="carbon"/>
      <geom class="visual" type="capsule" size="0.006" fromto="0 0 -0.01 -0.053033 0.053033 -0.01" material="carbon"/>
      <geom class="visual" type="capsule" size="0.006" fromto="0 0 -0.01 -0.053033 -0.053033 -0.01" material="carbon"/>
      <geom class="visual" type="capsule" size="0.006" fromto="0 0 -0.01 0.053033 -0.053033 -0.01" material="carbon"/>
      <geom class="visual" type="cylinder" size="0.0135 0.008" pos="0.053033 0.053033 0.002" material="motor"/>
      <geom class="visual" type="cylinder" size="0.0135 0.008" pos="-0.053033 0.053033 0.002" material="motor"/>
      <geom class="visual" type="cylinder" size="0.0135 0.008" pos="-0.053033 -0.053033 0.002" material="motor"/>
      <geom class="visual" type="cylinder" size="0.0135 0.008" pos="0.053033 -0.053033 0.002" material="motor"/>
      <geom class="visual" type="cylinder" size="0.0445 0.001" pos="0.053033 0.053033 0.015" material="prop_ccw"/>
      <geom class="visual" type="cylinder" size="0.0445 0.001" pos="-0.053033 0.053033 0.015" material="prop_cw"/>
      <geom class="visual" type="cylinder" size="0.0445 0.001" pos="-0.053033 -0.053033 0.015" material="prop_ccw"/>
      <geom class="visual" type="cylinder" size="0.0445 0.001" pos="0.053033 -0.053033 0.015" material="prop_cw"/>
      <geom class="visual" type="cylinder" size="0.045 0.01" pos="0.053033 0.053033 0.015" material="duct"/>
      <geom class="visual" type="cylinder" size="0.045 0.01" pos="-0.053033 0.053033 0.015" material="duct"/>
      <geom class="visual" type="cylinder" size="0.045 0.01" pos="-0.053033 -0.053033 0.015" material="duct"/>
      <geom class="visual" type="cylinder" size="0.045 0.01" pos="0.053033 -0.053033 0.015" material="duct"/>
      <geom class="visual" type="box" size="0.02 0.02 0.01" pos="0 0 0.005" material="electronics"/>
      <geom class="visual" type="box" size="0.0375 0.0175 0.0175" pos="0 0 0.033" material="battery"/>
      <geom class="visual" type="box" size="0.035 0.0225 0.0075" pos="0 0 -0.0205" material="electronics"/>
      <geom class="visual" type="capsule" size="0.006" fromto="0 0 -0.028 0 0 -0.045" material="carbon"/>
      <geom class="visual" type="sphere" size="0.01" pos="0 0 -0.05" material="hardpoint"/>

      <!-- Collision: hull, hardpoint mount, and one duct disc per rotor (tips at 0.12 m). -->
      <geom name="hull" class="collision" type="box" size="0.045 0.035 0.04" pos="0 0 0.01"/>
      <geom name="mount" class="collision" type="capsule" size="0.01" fromto="0 0 -0.03 0 0 -0.05"/>
      <geom name="prop0" class="rotor" pos="0.0530330085889911 0.0530330085889911 0.015"/>
      <geom name="prop1" class="rotor" pos="-0.0530330085889911 0.0530330085889911 0.015"/>
      <geom name="prop2" class="rotor" pos="-0.0530330085889911 -0.0530330085889911 0.015"/>
      <geom name="prop3" class="rotor" pos="0.0530330085889911 -0.0530330085889911 0.015"/>

      <!-- Thrust acts along body z at the rotor hubs; payload boom joint at the hardpoint. -->
      <site name="rotor0" pos="0.0530330085889911 0.0530330085889911 0.015"/>
      <site name="rotor1" pos="-0.0530330085889911 0.0530330085889911 0.015"/>
      <site name="rotor2" pos="-0.0530330085889911 -0.0530330085889911 0.015"/>
      <site name="rotor3" pos="0.0530330085889911 -0.0530330085889911 0.015"/>
      <site name="hardpoint" pos="0 0 -0.05" size="0.008"/>
      <site name="imu" pos="0 0 0"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="thrust0" class="quadrotor" site="rotor0" gear="0 0 1 0 0 -0.012"/>
    <motor name="thrust1" class="quadrotor" site="rotor1" gear="0 0 1 0 0 0.012"/>
    <motor name="thrust2" class="quadrotor" site="rotor2" gear="0 0 1 0 0 -0.012"/>
    <motor name="thrust3" class="quadrotor" site="rotor3" gear="0 0 1 0 0 0.012"/>
  </actuator>

  <sensor>
    <gyro name="gyro" site="imu"/>
    <framequat name="orientation" objtype="site" objname="imu"/>
  </sensor>

  <keyframe>
    <!-- ctrl = m g / 4 = 1.0 * 9.81 / 4 [N] per rotor. -->
    <key name="hover" qpos="0 0 1 1 0 0 0" ctrl="2.4525 2.4525 2.4525 2.4525"/>
  </keyframe>
</mujoco>
