<!--
  uram-sim quadrotor: a 1.5 kg X-frame with four site-mounted thrust actuators.

  This file gives the structure (bodies, sites, geoms, actuators, sensors). Its physical
  numbers are those of uram_sim.sim.quadrotor.QuadrotorParams() and the scene compiler
  overwrites them from the QuadrotorParams it is given, so the dataclass is the one
  source of truth for mass, inertia, arm length, thrust limits, motor lag and yaw torque.

  Rotors (seen from above, x forward, y left): 0 front-left (CCW), 1 back-left (CW),
  2 back-right (CCW), 3 front-right (CW). A CCW rotor's reaction torque is clockwise
  (negative about z), hence the sign of the sixth gear entry.
-->
<mujoco model="uram-quadrotor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <default class="collision">
      <geom group="3" density="0" rgba="1 0 0 0.3"/>
    </default>
    <default class="rotor">
      <general dyntype="filter" dynprm="0.025" gaintype="fixed" gainprm="1" biastype="none"
               ctrlrange="0 7.3575"/>
    </default>
  </default>
  <worldbody>
    <body name="quadrotor" pos="0 0 1">
      <freejoint name="quadrotor"/>
      <inertial pos="0 0 0" mass="1.5" diaginertia="0.02 0.02 0.035"/>
      <geom name="hull_visual" class="visual" type="box" size="0.09 0.07 0.035" rgba="0.15 0.15 0.18 1"/>
      <geom name="arm0_visual" class="visual" type="capsule" fromto="0 0 0  0.1626 0.1626 0" size="0.012" rgba="0.3 0.3 0.3 1"/>
      <geom name="arm1_visual" class="visual" type="capsule" fromto="0 0 0 -0.1626 0.1626 0" size="0.012" rgba="0.3 0.3 0.3 1"/>
      <geom name="arm2_visual" class="visual" type="capsule" fromto="0 0 0 -0.1626 -0.1626 0" size="0.012" rgba="0.3 0.3 0.3 1"/>
      <geom name="arm3_visual" class="visual" type="capsule" fromto="0 0 0  0.1626 -0.1626 0" size="0.012" rgba="0.3 0.3 0.3 1"/>
      <geom name="prop0_visual" class="visual" type="cylinder" pos=" 0.1626  0.1626 0.03" size="0.12 0.004" rgba="0.9 0.4 0.1 0.6"/>
      <geom name="prop1_visual" class="visual" type="cylinder" pos="-0.1626  0.1626 0.03" size="0.12 0.004" rgba="0.2 0.2 0.2 0.6"/>
      <geom name="prop2_visual" class="visual" type="cylinder" pos="-0.1626 -0.1626 0.03" size="0.12 0.004" rgba="0.2 0.2 0.2 0.6"/>
      <geom name="prop3_visual" class="visual" type="cylinder" pos=" 0.1626 -0.1626 0.03" size="0.12 0.004" rgba="0.9 0.4 0.1 0.6"/>
      <geom name="hull_collision" class="collision" type="box" size="0.09 0.07 0.04"/>
      <geom name="prop0_collision" class="collision" type="cylinder" pos=" 0.1626  0.1626 0.03" size="0.12 0.01"/>
      <geom name="prop1_collision" class="collision" type="cylinder" pos="-0.1626  0.1626 0.03" size="0.12 0.01"/>
      <geom name="prop2_collision" class="collision" type="cylinder" pos="-0.1626 -0.1626 0.03" size="0.12 0.01"/>
      <geom name="prop3_collision" class="collision" type="cylinder" pos=" 0.1626 -0.1626 0.03" size="0.12 0.01"/>
      <site name="imu" pos="0 0 0"/>
      <site name="rotor0" pos=" 0.1626  0.1626 0.03"/>
      <site name="rotor1" pos="-0.1626  0.1626 0.03"/>
      <site name="rotor2" pos="-0.1626 -0.1626 0.03"/>
      <site name="rotor3" pos=" 0.1626 -0.1626 0.03"/>
    </body>
  </worldbody>
  <actuator>
    <general name="rotor0" class="rotor" site="rotor0" gear="0 0 1 0 0 -0.016"/>
    <general name="rotor1" class="rotor" site="rotor1" gear="0 0 1 0 0  0.016"/>
    <general name="rotor2" class="rotor" site="rotor2" gear="0 0 1 0 0 -0.016"/>
    <general name="rotor3" class="rotor" site="rotor3" gear="0 0 1 0 0  0.016"/>
  </actuator>
  <sensor>
    <gyro name="gyro" site="imu"/>
    <accelerometer name="accelerometer" site="imu"/>
    <framequat name="orientation" objtype="site" objname="imu"/>
  </sensor>
</mujoco>
