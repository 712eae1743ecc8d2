//! Local NED <-> latitude/longitude on a flat earth around an origin: what autopilots use for
//! their local frame over the few kilometres a search covers (the error is below a metre within
//! 10 km of the origin).

/// Equatorial radius of WGS-84, metres.
pub const EARTH_RADIUS_M: f64 = 6_378_137.0;

/// Latitude and longitude, degrees, of the point `n_m` north and `e_m` east of the origin.
pub fn ned_to_lat_lon(origin_lat_deg: f64, origin_lon_deg: f64, n_m: f64, e_m: f64) -> (f64, f64) {
    let lat = origin_lat_deg + (n_m / EARTH_RADIUS_M).to_degrees();
    let lon =
        origin_lon_deg + (e_m / (EARTH_RADIUS_M * origin_lat_deg.to_radians().cos())).to_degrees();
    (lat, lon)
}

/// The origin, degrees, from which a point at `lat_deg, lon_deg` lies `n_m` north and `e_m`
/// east: the inverse of [`ned_to_lat_lon`] for the origin.
pub fn origin_of(lat_deg: f64, lon_deg: f64, n_m: f64, e_m: f64) -> (f64, f64) {
    let origin_lat = lat_deg - (n_m / EARTH_RADIUS_M).to_degrees();
    let origin_lon =
        lon_deg - (e_m / (EARTH_RADIUS_M * origin_lat.to_radians().cos())).to_degrees();
    (origin_lat, origin_lon)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn one_metre_north_and_east() {
        let (lat, lon) = ned_to_lat_lon(45.0, 11.0, 1.0, 1.0);
        // 1 m of latitude = 1 / (R pi / 180) degrees.
        assert_relative_eq!(lat - 45.0, 8.983_152_841e-6, epsilon = 1e-14);
        assert_relative_eq!(
            lon - 11.0,
            8.983_152_841e-6 / 45f64.to_radians().cos(),
            epsilon = 1e-13
        );
    }

    #[test]
    fn origin_inverts_the_offset() {
        let (lat, lon) = ned_to_lat_lon(-35.363_261, 149.165_23, 250.0, -120.0);
        let (olat, olon) = origin_of(lat, lon, 250.0, -120.0);
        assert_relative_eq!(olat, -35.363_261, epsilon = 1e-12);
        assert_relative_eq!(olon, 149.165_23, epsilon = 1e-9);
    }
}
