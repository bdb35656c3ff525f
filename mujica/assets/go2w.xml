<!--
  Unitree Go2-W for mujica, written from docs/robot_facts.md (Unitree's go2w_description URDF):
  link masses, COMs, inertias, joint origins, axes, ranges and effort/velocity limits. Total mass 19.52 kg.

  Joints and actuators are in the Unitree SDK motor order: legs FR, FL, RR, RL x (hip, thigh, calf),
  then wheels FR, FL, RR, RL. Actuators are MuJoCo DC motors with the PD law and the torque-speed
  envelope inside (see <actuator>): this file alone drives the real motor limits in any MuJoCo tool.

  Collision shapes are primitives, named after their bodies so that the 18 segments of the
  paper's privileged state (base, head, 4 hips, 4 thighs, 4 calves, 4 wheels) are selected by name.
  Wheels are cylinders (radius 0.086 m, width 0.052 m): the true tyre shape, so the wheel has a
  flat tread that resists tipping sideways and a square edge that meets a stair riser where the
  real tyre does; a sphere of the same radius would be 0.17 m wide and touch risers 6 cm early.
  Robot geoms collide with the ground (contype bit 2 / conaffinity bit 1 against the ground's 1 / 2)
  and with each other (bit 4 in both): legs with legs and with the trunk, so a leg cannot pass through
  another or through the trunk when the robot rolls over. MuJoCo skips parent-child pairs; no two
  robot geoms touch in the default pose.

  Physics at 200 Hz (timestep 0.005 s); the policy runs at 50 Hz, 4 substeps per action.
-->
<mujoco model="go2w">
  <compiler angle="radian" autolimits="true"/>
  <!-- solver iterations capped: Newton converges in a few on these contacts; the caps only bound
       the rare hard step (mujica's docs/decisions.md) -->
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" iterations="10" ls_iterations="10"/>

  <default>
    <default class="go2w">
      <!-- armature: reflected rotor inertia, an estimate (no datasheet value is public). It also keeps
           the explicit wheel velocity loop (Kd 0.5 at 5 ms) well inside its stability bound. -->
      <joint armature="0.01" damping="0.0"/>
      <default class="hip"><joint axis="1 0 0" range="-1.0472 1.0472"/></default>
      <default class="thigh"><joint axis="0 1 0"/></default>
      <!-- the calf drive goes through a 1.5x linkage: reflected inertia scales with its square -->
      <default class="calf"><joint axis="0 1 0" range="-2.7227 -0.83776" armature="0.0225"/></default>
      <default class="wheel"><joint axis="0 1 0" armature="0.002"/></default>
      <default class="collision">
        <geom contype="6" conaffinity="5" condim="3" friction="0.8 0.005 0.0001" rgba="0.75 0.75 0.8 1" mass="0"/>
        <default class="tyre">
          <geom type="cylinder" size="0.086 0.026" zaxis="0 1 0" friction="0.8 0.005 0.0001" rgba="0.1 0.1 0.1 1"/>
        </default>
      </default>
      <default class="visual"><geom contype="0" conaffinity="0" group="1" mass="0"/></default>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>

  <worldbody>
    <light pos="0 0 4" dir="0.5 0.3 -1" directional="true"/>  <!-- slanted: risers and walls shade apart from treads -->
    <geom name="ground" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="2" friction="0.8 0.005 0.0001"/>
    <body name="base" pos="0 0 0.42" childclass="go2w">
      <freejoint name="root"/>
      <inertial pos="0.021112 0 -0.005366" mass="6.921" fullinertia="0.02448 0.098077 0.107 1.2166e-4 1.4849e-3 -3.12e-5"/>
      <geom name="base" class="collision" type="box" size="0.1881 0.04675 0.057"/>
      <site name="imu" pos="-0.02557 0 0.04232"/>
      <body name="head" pos="0.285 0 0.01">
        <inertial pos="0 0 0" mass="0.002" diaginertia="1e-6 1e-6 1e-6"/>
        <geom name="head_upper" class="collision" type="cylinder" size="0.06 0.045" zaxis="0 1 0"/>
        <geom name="head_lower" class="collision" type="sphere" size="0.06" pos="0.008 0 -0.07"/>
      </body>
      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.00194 -0.000105" mass="0.678" diaginertia="4.8e-4 8.84e-4 5.96e-4"/>
        <joint name="FR_hip_joint" class="hip"/>
        <geom name="FR_hip" class="collision" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152" diaginertia="5.84e-3 5.8e-3 1.03e-3"/>
          <joint name="FR_thigh_joint" class="thigh" range="-1.5708 3.4907"/>
          <geom name="FR_thigh" class="collision" type="capsule" size="0.02" fromto="0 0 -0.03 0 0 -0.19"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 0.000975 -0.115" mass="0.154" diaginertia="1.08e-3 1.1e-3 3.29e-5"/>
            <joint name="FR_calf_joint" class="calf"/>
            <geom name="FR_calf" class="collision" type="capsule" size="0.015" fromto="0.008 0 -0.02 0 0 -0.13"/>
            <body name="FR_hub" pos="0 -0.01 -0.2264">
              <inertial pos="0 0 0" mass="0.646" diaginertia="1e-3 1.6e-3 1e-3"/>
              <geom class="visual" type="cylinder" size="0.05 0.025" zaxis="0 1 0" rgba="0.2 0.2 0.2 1"/>
            </body>
            <body name="FR_wheel" pos="0 0 -0.2264">
              <inertial pos="0 -0.06 0" mass="0.52" diaginertia="7e-4 1.2e-3 7e-4"/>
              <joint name="FR_wheel_joint" class="wheel"/>
              <geom name="FR_wheel" class="tyre" pos="0 -0.048 0"/>
            </body>
          </body>
        </body>
      </body>
      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial pos="-0.0054 0.00194 -0.000105" mass="0.678" diaginertia="4.8e-4 8.84e-4 5.96e-4"/>
        <joint name="FL_hip_joint" class="hip"/>
        <geom name="FL_hip" class="collision" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152" diaginertia="5.84e-3 5.8e-3 1.03e-3"/>
          <joint name="FL_thigh_joint" class="thigh" range="-1.5708 3.4907"/>
          <geom name="FL_thigh" class="collision" type="capsule" size="0.02" fromto="0 0 -0.03 0 0 -0.19"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 -0.000975 -0.115" mass="0.154" diaginertia="1.08e-3 1.1e-3 3.29e-5"/>
            <joint name="FL_calf_joint" class="calf"/>
            <geom name="FL_calf" class="collision" type="capsule" size="0.015" fromto="0.008 0 -0.02 0 0 -0.13"/>
            <body name="FL_hub" pos="0 0.01 -0.2264">
              <inertial pos="0 0 0" mass="0.646" diaginertia="1e-3 1.6e-3 1e-3"/>
              <geom class="visual" type="cylinder" size="0.05 0.025" zaxis="0 1 0" rgba="0.2 0.2 0.2 1"/>
            </body>
            <body name="FL_wheel" pos="0 0 -0.2264">
              <inertial pos="0 0.06 0" mass="0.52" diaginertia="7e-4 1.2e-3 7e-4"/>
              <joint name="FL_wheel_joint" class="wheel"/>
              <geom name="FL_wheel" class="tyre" pos="0 0.048 0"/>
            </body>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.00194 -0.000105" mass="0.678" diaginertia="4.8e-4 8.84e-4 5.96e-4"/>
        <joint name="RR_hip_joint" class="hip"/>
        <geom name="RR_hip" class="collision" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152" diaginertia="5.84e-3 5.8e-3 1.03e-3"/>
          <joint name="RR_thigh_joint" class="thigh" range="-0.5236 4.5379"/>
          <geom name="RR_thigh" class="collision" type="capsule" size="0.02" fromto="0 0 -0.03 0 0 -0.19"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 0.000975 -0.115" mass="0.154" diaginertia="1.08e-3 1.1e-3 3.29e-5"/>
            <joint name="RR_calf_joint" class="calf"/>
            <geom name="RR_calf" class="collision" type="capsule" size="0.015" fromto="0.008 0 -0.02 0 0 -0.13"/>
            <body name="RR_hub" pos="0 -0.01 -0.2264">
              <inertial pos="0 0 0" mass="0.646" diaginertia="1e-3 1.6e-3 1e-3"/>
              <geom class="visual" type="cylinder" size="0.05 0.025" zaxis="0 1 0" rgba="0.2 0.2 0.2 1"/>
            </body>
            <body name="RR_wheel" pos="0 0 -0.2264">
              <inertial pos="0 -0.06 0" mass="0.52" diaginertia="7e-4 1.2e-3 7e-4"/>
              <joint name="RR_wheel_joint" class="wheel"/>
              <geom name="RR_wheel" class="tyre" pos="0 -0.048 0"/>
            </body>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.00194 -0.000105" mass="0.678" diaginertia="4.8e-4 8.84e-4 5.96e-4"/>
        <joint name="RL_hip_joint" class="hip"/>
        <geom name="RL_hip" class="collision" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152" diaginertia="5.84e-3 5.8e-3 1.03e-3"/>
          <joint name="RL_thigh_joint" class="thigh" range="-0.5236 4.5379"/>
          <geom name="RL_thigh" class="collision" type="capsule" size="0.02" fromto="0 0 -0.03 0 0 -0.19"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 -0.000975 -0.115" mass="0.154" diaginertia="1.08e-3 1.1e-3 3.29e-5"/>
            <joint name="RL_calf_joint" class="calf"/>
            <geom name="RL_calf" class="collision" type="capsule" size="0.015" fromto="0.008 0 -0.02 0 0 -0.13"/>
            <body name="RL_hub" pos="0 0.01 -0.2264">
              <inertial pos="0 0 0" mass="0.646" diaginertia="1e-3 1.6e-3 1e-3"/>
              <geom class="visual" type="cylinder" size="0.05 0.025" zaxis="0 1 0" rgba="0.2 0.2 0.2 1"/>
            </body>
            <body name="RL_wheel" pos="0 0 -0.2264">
              <inertial pos="0 0.06 0" mass="0.52" diaginertia="7e-4 1.2e-3 7e-4"/>
              <joint name="RL_wheel_joint" class="wheel"/>
              <geom name="RL_wheel" class="tyre" pos="0 0.048 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- MuJoCo's DC motors, SDK order. Legs in position mode (ctrl = target angle), wheels in velocity
         mode (ctrl = target speed); controller = "kp ki kd slew Imax Vmax": the PD law in torque units,
         applied every substep. nominal = "V stall no-load-speed" and saturation = the current-limit
         torque give the envelope: flat at the peak up to half the no-load speed, then linear to zero;
         full torque when braking. The calves hold their limit at the default calf angle (34.77 of
         35.55 N*m); mujica updates it from the calf angle every policy step (Fig. 3's linkage).
         Every number comes from mujica/robot.py and MotorConfig (mujica/motor.py actuator_constants);
         a test holds this file to them. -->
    <dcmotor name="FR_hip" joint="FR_hip_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FR_thigh" joint="FR_thigh_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FR_calf" joint="FR_calf_joint" nominal="24 69.54829649 20.07" saturation="34.77414824" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FL_hip" joint="FL_hip_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FL_thigh" joint="FL_thigh_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FL_calf" joint="FL_calf_joint" nominal="24 69.54829649 20.07" saturation="34.77414824" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RR_hip" joint="RR_hip_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RR_thigh" joint="RR_thigh_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RR_calf" joint="RR_calf_joint" nominal="24 69.54829649 20.07" saturation="34.77414824" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RL_hip" joint="RL_hip_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RL_thigh" joint="RL_thigh_joint" nominal="24 47.4 30.1" saturation="23.7" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="RL_calf" joint="RL_calf_joint" nominal="24 69.54829649 20.07" saturation="34.77414824" controller="40 0 1 0 0 24" input="pos"/>
    <dcmotor name="FR_wheel" joint="FR_wheel_joint" nominal="24 47.4 30.1" saturation="23.7" controller="0 0 0.5 0 0 24" input="vel"/>
    <dcmotor name="FL_wheel" joint="FL_wheel_joint" nominal="24 47.4 30.1" saturation="23.7" controller="0 0 0.5 0 0 24" input="vel"/>
    <dcmotor name="RR_wheel" joint="RR_wheel_joint" nominal="24 47.4 30.1" saturation="23.7" controller="0 0 0.5 0 0 24" input="vel"/>
    <dcmotor name="RL_wheel" joint="RL_wheel_joint" nominal="24 47.4 30.1" saturation="23.7" controller="0 0 0.5 0 0 24" input="vel"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <!-- one contact sensor per collision segment: found (number of contacts) and net force -->
    <contact name="contact_base" body1="base" data="found force" reduce="netforce"/>
    <contact name="contact_head" body1="head" data="found force" reduce="netforce"/>
    <contact name="contact_FR_hip" body1="FR_hip" data="found force" reduce="netforce"/>
    <contact name="contact_FL_hip" body1="FL_hip" data="found force" reduce="netforce"/>
    <contact name="contact_RR_hip" body1="RR_hip" data="found force" reduce="netforce"/>
    <contact name="contact_RL_hip" body1="RL_hip" data="found force" reduce="netforce"/>
    <contact name="contact_FR_thigh" body1="FR_thigh" data="found force" reduce="netforce"/>
    <contact name="contact_FL_thigh" body1="FL_thigh" data="found force" reduce="netforce"/>
    <contact name="contact_RR_thigh" body1="RR_thigh" data="found force" reduce="netforce"/>
    <contact name="contact_RL_thigh" body1="RL_thigh" data="found force" reduce="netforce"/>
    <contact name="contact_FR_calf" body1="FR_calf" data="found force" reduce="netforce"/>
    <contact name="contact_FL_calf" body1="FL_calf" data="found force" reduce="netforce"/>
    <contact name="contact_RR_calf" body1="RR_calf" data="found force" reduce="netforce"/>
    <contact name="contact_RL_calf" body1="RL_calf" data="found force" reduce="netforce"/>
    <contact name="contact_FR_wheel" body1="FR_wheel" data="found force" reduce="netforce"/>
    <contact name="contact_FL_wheel" body1="FL_wheel" data="found force" reduce="netforce"/>
    <contact name="contact_RR_wheel" body1="RR_wheel" data="found force" reduce="netforce"/>
    <contact name="contact_RL_wheel" body1="RL_wheel" data="found force" reduce="netforce"/>
  </sensor>

  <keyframe>
    <!-- standing on the default pose (hip 0, thigh 0.8, calf -1.5) -->
    <key name="home" qpos="0 0 0.41 1 0 0 0  0 0.8 -1.5 0 0 0.8 -1.5 0 0 0.8 -1.5 0 0 0.8 -1.5 0"/>
  </keyframe>
</mujoco>
