<mujoco model="quadrotor">
  <!--
    Compact X-configuration quadrotor, 1.2 kg class, 5-inch rotors.
    Every number here is listed with its unit and source in README.md and must
    agree with controllers/vehicle.py (QuadrotorParams); mjsim/assembly.py reads
    the compiled model back and refuses to run on a mismatch.

    Body frame: origin at the centre of mass, x forward, z up.
    Rotor k sits at azimuth 45 + 90 k deg, arm length 0.10 m; spin directions
    (+1 = counter-clockwise seen from above) are +1, -1, +1, -1. A CCW rotor's
    reaction torque on the body is clockwise, so gear[5] = -spin * 0.016 m.
  -->
  <compiler autolimits="true" angle="radian"/>

  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <default class="quadrotor">
      <!-- The body's mass and inertia come from its <inertial>; geoms carry none. -->
      <geom mass="0"/>
      <site group="5" size="0.006" rgba="1 0.2 0.2 1"/>
      <motor ctrllimited="true" ctrlrange="0 12.5"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
      </default>
      <default class="collision">
        <geom group="3" rgba="0.6 0.6 0.9 0.4"/>
        <default class="rotor">
          <geom type="cylinder" size="0.0635 0.01"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <material name="carbon" rgba="0.12 0.12 0.13 1" specular="0.4" shininess="0.3"/>
    <material name="battery" rgba="0.85 0.45 0.1 1" specular="0.2"/>
    <material name="motor" rgba="0.55 0.57 0.6 1" specular="0.8" shininess="0.6"/>
    <material name="prop_ccw" rgba="0.2 0.5 0.9 0.35"/>
    <material name="prop_cw" rgba="0.9 0.3 0.2 0.35"/>
    <material name="hardpoint" rgba="0.95 0.85 0.2 1" specular="0.6"/>
  </asset>

  <worldbody>
    <body name="quadrotor" pos="0 0 0.1" childclass="quadrotor">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="1.2" diaginertia="0.004 0.004 0.005"/>
      <camera name="track" mode="track" pos="-1.2 0 0.6" xyaxes="0 -1 0 0.45 0 0.9"/>

      <!-- Visual: frame plate, arms, motors, spinning-prop discs, battery, hardpoint mount. -->
      <geom name="plate" class="visual" type="box" size="0.055 0.04 0.004" material="carbon"/>
      <geom class="visual" type="capsule" size="0.007" fromto="0 0 0 0.070711 0.070711 0" material="carbon"/>
      <geom class="visual" type="capsule" size="0.007" fromto="0 0 0 -0.070711 0.070711 0" material="carbon"/>
      <geom class="visual" type="capsule" size="0.007" fromto="0 0 0 -0.070711 -0.070711 0" material="carbon"/>
      <geom class="visual" type="capsule" size="0.007" fromto="0 0 0 0.070711 -0.070711 0" material="carbon"/>
      <geom class="visual" type="cylinder" size="0.014 0.011" pos="0.070711 0.070711 0.015" material="motor"/>
      <geom class="visual" type="cylinder" size="0.014 0.011" pos="-0.070711 0.070711 0.015" material="motor"/>
      <geom class="visual" type="cylinder" size="0.014 0.011" pos="-0.070711 -0.070711 0.015" material="motor"/>
      <geom class="visual" type="cylinder" size="0.014 0.011" pos="0.070711 -0.070711 0.015" material="motor"/>
      <geom class="visual" type="cylinder" size="0.0635 0.0015" pos="0.070711 0.070711 0.03" material="prop_ccw"/>
      <geom class="visual" type="cylinder" size="0.0635 0.0015" pos="-0.070711 0.070711 0.03" material="prop_cw"/>
      <geom class="visual" type="cylinder" size="0.0635 0.0015" pos="-0.070711 -0.070711 0.03" material="prop_ccw"/>
      <geom class="visual" type="cylinder" size="0.0635 0.0015" pos="0.070711 -0.070711 0.03" material="prop_cw"/>
      <geom class="visual" type="box" size="0.055 0.022 0.018" pos="0 0 0.024" material="battery"/>
      <geom class="visual" type="capsule" size="0.007" fromto="0 0 -0.004 0 0 -0.068" material="carbon"/>
      <geom class="visual" type="sphere" size="0.012" pos="0 0 -0.08" material="hardpoint"/>

      <!-- Collision: hull, hardpoint mount, and one disc per rotor (tips at 0.1635 m). -->
      <geom name="hull" class="collision" type="box" size="0.06 0.045 0.03" pos="0 0 0.012"/>
      <geom name="mount" class="collision" type="capsule" size="0.012" fromto="0 0 -0.018 0 0 -0.08"/>
      <geom name="prop0" class="rotor" pos="0.070711 0.070711 0.03"/>
      <geom name="prop1" class="rotor" pos="-0.070711 0.070711 0.03"/>
      <geom name="prop2" class="rotor" pos="-0.070711 -0.070711 0.03"/>
      <geom name="prop3" class="rotor" pos="0.070711 -0.070711 0.03"/>

      <!-- Thrust acts along body z at the rotor hubs; payload boom joint at the hardpoint. -->
      <site name="rotor0" pos="0.0707106781186548 0.0707106781186548 0.03"/>
      <site name="rotor1" pos="-0.0707106781186548 0.0707106781186548 0.03"/>
      <site name="rotor2" pos="-0.0707106781186548 -0.0707106781186548 0.03"/>
      <site name="rotor3" pos="0.0707106781186548 -0.0707106781186548 0.03"/>
      <site name="hardpoint" pos="0 0 -0.08" size="0.01"/>
      <site name="imu" pos="0 0 0"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="thrust0" class="quadrotor" site="rotor0" gear="0 0 1 0 0 -0.016"/>
    <motor name="thrust1" class="quadrotor" site="rotor1" gear="0 0 1 0 0 0.016"/>
    <motor name="thrust2" class="quadrotor" site="rotor2" gear="0 0 1 0 0 -0.016"/>
    <motor name="thrust3" class="quadrotor" site="rotor3" gear="0 0 1 0 0 0.016"/>
  </actuator>

  <sensor>
    <gyro name="gyro" site="imu"/>
    <framequat name="orientation" objtype="site" objname="imu"/>
  </sensor>

  <keyframe>
    <!-- ctrl = m g / 4 = 1.2 * 9.81 / 4 [N] per rotor. -->
    <key name="hover" qpos="0 0 1 1 0 0 0" ctrl="2.943 2.943 2.943 2.943"/>
  </keyframe>
</mujoco>
