//! The nuScenes taxonomy as the synthetic world writes it: the 23 categories of nuScenes v1.0
//! (names exact, descriptions paraphrased), the 8 attributes, and the size distributions of the
//! object kinds the world places.

use bevcon_data::boxes::DetectionClass;

/// The nuScenes v1.0 categories (name, description). All are written to `category.json`,
/// including those the world never places, as in the real tables.
pub const CATEGORIES: [(&str, &str); 23] = [
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs. If a person is in the wheelchair, include in the annotation."),
    ("human.pedestrian.stroller", "Strollers. If a person is in the stroller, include in the annotation."),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle, e.g. skateboard, segway, or scooter, on which the person typically travels in a upright position. Driver and (if applicable) rider should be included in the bounding box along with the vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, mini-vans, SUVs and jeeps. If the vehicle is designed to carry more than 10 people use vehicle.bus. If it is primarily designed to haul cargo use vehicle.truck."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly (at the speed of standard cars) on the road surface. This category includes all motorcycles, vespas and scooters."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds either on road surface, sidewalks or bike paths."),
    ("vehicle.bus.bendy", "Bendy bus subcategory. Annotate each section of the bendy bus individually."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors. Trailers hauled after a semi-tractor should be labeled as vehicle.trailer"),
    ("vehicle.construction", "Vehicles primarily designed for construction. Typically very slow moving or stationary. Cranes and extremities of construction vehicles are only included in annotations if they interfere with traffic. Trucks used to haul rocks or building materials are considered vehicle.truck rather than construction vehicles."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles including police bicycles and motorcycles."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene in order to redirect traffic. Commonly used at construction sites. This includes concrete barrier, metal barrier and water barrier. No fences."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull. For example dolleys, wheel barrows, garbage-bins, or shopping carts."),
    ("movable_object.debris", "Movable object that is left on the driveable surface that is too large to be driven over safely, e.g tree branch, full trash bag etc."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row. It includes all the bikes parked in it and any empty slots that are intended for parking bikes."),
];

/// The 8 nuScenes attributes (name, description).
pub const ATTRIBUTES: [(&str, &str); 8] = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
];

/// What an object looks like (its mesh family). The category follows from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kind {
    /// `vehicle.car` (sedan, SUV, hatchback, van variants).
    Car,
    /// `vehicle.truck` (box truck, pick-up, semi-tractor variants).
    Truck,
    /// `vehicle.bus.rigid`.
    BusRigid,
    /// `vehicle.bus.bendy` (one articulated section per annotation).
    BusBendy,
    /// `vehicle.trailer`.
    Trailer,
    /// `vehicle.construction` (excavator, loader).
    Construction,
    /// `human.pedestrian.adult`.
    Adult,
    /// `human.pedestrian.child`.
    Child,
    /// `human.pedestrian.construction_worker` (high-visibility vest, helmet).
    Worker,
    /// `human.pedestrian.police_officer`.
    Police,
    /// `vehicle.motorcycle`.
    Motorcycle,
    /// `vehicle.bicycle`.
    Bicycle,
    /// `movable_object.trafficcone`.
    Cone,
    /// `movable_object.barrier` (concrete, plastic or striped board).
    Barrier,
    /// `animal` (a dog).
    Animal,
    /// `movable_object.debris`.
    Debris,
    /// `movable_object.pushable_pullable` (a garbage bin).
    Pushable,
    /// `static_object.bicycle_rack` (the rack; its bicycles are separate objects).
    BicycleRack,
}

impl Kind {
    /// The nuScenes category name.
    pub fn category(self) -> &'static str {
        match self {
            Kind::Car => "vehicle.car",
            Kind::Truck => "vehicle.truck",
            Kind::BusRigid => "vehicle.bus.rigid",
            Kind::BusBendy => "vehicle.bus.bendy",
            Kind::Trailer => "vehicle.trailer",
            Kind::Construction => "vehicle.construction",
            Kind::Adult => "human.pedestrian.adult",
            Kind::Child => "human.pedestrian.child",
            Kind::Worker => "human.pedestrian.construction_worker",
            Kind::Police => "human.pedestrian.police_officer",
            Kind::Motorcycle => "vehicle.motorcycle",
            Kind::Bicycle => "vehicle.bicycle",
            Kind::Cone => "movable_object.trafficcone",
            Kind::Barrier => "movable_object.barrier",
            Kind::Animal => "animal",
            Kind::Debris => "movable_object.debris",
            Kind::Pushable => "movable_object.pushable_pullable",
            Kind::BicycleRack => "static_object.bicycle_rack",
        }
    }

    /// The detection class (None for the distractor categories).
    pub fn class(self) -> Option<DetectionClass> {
        DetectionClass::from_category(self.category())
    }

    /// Whether this is a pedestrian kind.
    pub fn is_pedestrian(self) -> bool {
        matches!(self, Kind::Adult | Kind::Child | Kind::Worker | Kind::Police)
    }

    /// Whether this is a two-wheeler.
    pub fn is_cycle(self) -> bool {
        matches!(self, Kind::Motorcycle | Kind::Bicycle)
    }

    /// Whether this kind takes the `vehicle.*` attributes.
    pub fn is_vehicle(self) -> bool {
        matches!(
            self,
            Kind::Car | Kind::Truck | Kind::BusRigid | Kind::BusBendy | Kind::Trailer | Kind::Construction
        )
    }

    /// Mean size `[w, l, h]` (metres) and its standard deviation, nuScenes-like. Cycles and
    /// pedestrians are adjusted for riders / posture by the world.
    pub fn size_distribution(self) -> ([f64; 3], [f64; 3]) {
        match self {
            Kind::Car => ([1.95, 4.6, 1.73], [0.14, 0.42, 0.18]),
            Kind::Truck => ([2.5, 6.9, 2.8], [0.3, 1.6, 0.5]),
            Kind::BusRigid => ([2.95, 11.0, 3.5], [0.08, 0.9, 0.2]),
            Kind::BusBendy => ([2.95, 10.5, 3.4], [0.08, 0.6, 0.15]),
            Kind::Trailer => ([2.9, 12.0, 3.9], [0.2, 2.0, 0.35]),
            Kind::Construction => ([2.8, 6.4, 3.2], [0.35, 1.1, 0.45]),
            Kind::Adult => ([0.67, 0.73, 1.77], [0.08, 0.1, 0.09]),
            Kind::Child => ([0.52, 0.55, 1.25], [0.05, 0.06, 0.12]),
            Kind::Worker => ([0.7, 0.75, 1.78], [0.07, 0.1, 0.08]),
            Kind::Police => ([0.7, 0.75, 1.8], [0.06, 0.08, 0.07]),
            Kind::Motorcycle => ([0.77, 2.1, 1.47], [0.1, 0.18, 0.1]),
            Kind::Bicycle => ([0.6, 1.7, 1.3], [0.07, 0.12, 0.1]),
            Kind::Cone => ([0.41, 0.42, 1.07], [0.07, 0.07, 0.13]),
            Kind::Barrier => ([2.5, 0.5, 0.98], [0.45, 0.1, 0.12]),
            Kind::Animal => ([0.35, 0.9, 0.65], [0.06, 0.15, 0.1]),
            Kind::Debris => ([0.8, 1.0, 0.35], [0.25, 0.3, 0.1]),
            Kind::Pushable => ([0.62, 0.7, 1.05], [0.08, 0.1, 0.08]),
            Kind::BicycleRack => ([4.0, 1.8, 1.2], [1.0, 0.1, 0.05]),
        }
    }
}
